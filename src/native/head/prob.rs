//! `prob` (8 -> 1 channels, 3x3x3) with vector code, several output slices per tile: one output
//! channel leaves [`crate::native::conv::conv`]'s tiles one FMA per load, while each row loaded here
//! feeds the (up to) three output slices whose depth taps reach it. One kernel for both widths
//! (AVX-512: 4 slices x 4 rows of 16 lanes; AVX2: 2 slices x 4 rows of 8 lanes, within its 16
//! registers); each output sees the same fused multiply-adds in the same order at either.

use rayon::prelude::*;

use crate::native::conv::Padded;
use crate::native::isa::Level;
use crate::native::vector::{Vector, V256, V512};
use crate::native::Isa;

/// Rows per tile (the spare rows of [`Padded`]).
const ROWS: usize = 4;

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: jobs write disjoint (slice, row) ranges of the output; the pointer is only offset.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

/// `out[i]` (`h x w`) = `prob` of the `y` slices `i, i + 1, i + 2` (planes `slice * 8 + channel`
/// of `h x w`, border 1), for `i < out.len() / (h * w)`; `wt` is `[channel][kd][kh][kw]`.
///
/// # Safety
/// `isa` is a vector level; `y` holds `out.len() / (h * w) + 2` slices of `h x w` planes.
pub(super) unsafe fn prob(isa: Isa, y: &Padded, wt: &[f32; 216], out: &mut [f32]) {
    let (h, w) = (y.h, y.w);
    let nd = out.len() / (h * w);
    debug_assert!(y.c >= (nd + 2) * 8 && y.pad == 1);
    let level = isa.level();
    // Output slices per job.
    let slices = if level == Level::Avx512 { 4 } else { 2 };
    let tiles = h.div_ceil(ROWS);
    let ptr = SendPtr(out.as_mut_ptr());
    (0..nd.div_ceil(slices) * tiles).into_par_iter().for_each(|job| {
        let (i0, oy) = (job / tiles * slices, job % tiles * ROWS);
        let p = ptr;
        // SAFETY: per the caller's promise; this job writes slices i0.. and rows oy.. only.
        unsafe {
            match (level, (nd - i0).min(slices)) {
                (Level::Avx512, 1) => tile512::<1>(y, wt, i0, oy, p.0),
                (Level::Avx512, 2) => tile512::<2>(y, wt, i0, oy, p.0),
                (Level::Avx512, 3) => tile512::<3>(y, wt, i0, oy, p.0),
                (Level::Avx512, _) => tile512::<4>(y, wt, i0, oy, p.0),
                (_, 1) => tile256::<1>(y, wt, i0, oy, p.0),
                _ => tile256::<2>(y, wt, i0, oy, p.0),
            }
        }
    });
}

#[target_feature(enable = "avx512f")]
unsafe fn tile512<const K: usize>(y: &Padded, wt: &[f32; 216], i0: usize, oy: usize, out: *mut f32) {
    tile::<V512, K>(y, wt, i0, oy, out)
}

#[target_feature(enable = "avx2,fma")]
unsafe fn tile256<const K: usize>(y: &Padded, wt: &[f32; 216], i0: usize, oy: usize, out: *mut f32) {
    tile::<V256, K>(y, wt, i0, oy, out)
}

/// Output slices `i0..i0 + K`, rows `oy..oy + ROWS` (those inside).
// Registers are indexed by slice and row on purpose: the loops unroll into fixed names.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
unsafe fn tile<V: Vector, const K: usize>(y: &Padded, wt: &[f32; 216], i0: usize, oy: usize, out: *mut f32) {
    let (h, w, stride) = (y.h, y.w, y.stride);
    let data = y.data.as_ptr();
    let slice = 8 * y.plane_len();
    let valid = (h - oy).min(ROWS);
    for x0 in (0..w).step_by(V::LANES) {
        let n = (w - x0).min(V::LANES);
        let mut acc = [[V::zero(); ROWS]; K];
        for c in 0..8 {
            let base = data.add(y.plane_offset(i0 * 8 + c) + oy * stride + x0);
            // As in `conv`'s tiles: these rows are too many streams for the hardware prefetcher.
            // (64 values ahead: 4 AVX-512 vectors; one prefetch per 16 values at either width.)
            if x0 % 16 == 0 {
                for js in 0..K + 2 {
                    for r in 0..ROWS + 2 {
                        V::prefetch(base.wrapping_add(js * slice + r * stride + 64));
                    }
                }
            }
            for ky in 0..3 {
                let rows: [*const f32; ROWS] = std::array::from_fn(|r| base.add((ky + r) * stride));
                for kx in 0..3 {
                    for js in 0..K + 2 {
                        // Padded row oy + ky + r, column x0 + kx of y slice i0 + js: a tap of
                        // output (oy + r, x0) of the slices i0 + k with depth tap js - k.
                        let v: [V::R; ROWS] = std::array::from_fn(|r| V::load(rows[r].add(js * slice + kx)));
                        for k in 0..K {
                            if js >= k && js - k < 3 {
                                let wv = V::splat(*wt.get_unchecked(c * 27 + (js - k) * 9 + ky * 3 + kx));
                                for r in 0..ROWS {
                                    acc[k][r] = V::fmadd(wv, v[r], acc[k][r]);
                                }
                            }
                        }
                    }
                }
            }
        }
        for (k, rows) in acc.iter().enumerate() {
            for (r, a) in rows.iter().enumerate().take(valid) {
                V::store_n(out.add(((i0 + k) * h + oy + r) * w + x0), n, *a);
            }
        }
    }
}
