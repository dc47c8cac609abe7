//! `prob` (8 -> 1 channels, 3x3x3) with AVX-512, several output slices per tile: one output
//! channel leaves [`crate::native::conv::conv`]'s tiles one FMA per load, while each row loaded here
//! feeds the (up to) three output slices whose depth taps reach it.

use rayon::prelude::*;

use crate::native::conv::Padded;

/// Output slices per tile.
const SLICES: usize = 4;
/// Rows per tile (the spare rows of [`Padded`]).
const ROWS: usize = 4;
const LANES: usize = 16;

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: jobs write disjoint (slice, row) ranges of the output; the pointer is only offset.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

/// `out[i]` (`h x w`) = `prob` of the `y` slices `i, i + 1, i + 2` (planes `slice * 8 + channel`
/// of `h x w`, border 1), for `i < out.len() / (h * w)`; `wt` is `[channel][kd][kh][kw]`.
///
/// # Safety
/// The CPU supports AVX-512F; `y` holds `out.len() / (h * w) + 2` slices of `h x w` planes.
pub(super) unsafe fn prob(y: &Padded, wt: &[f32; 216], out: &mut [f32]) {
    let (h, w) = (y.h, y.w);
    let nd = out.len() / (h * w);
    debug_assert!(y.c >= (nd + 2) * 8 && y.pad == 1);
    let tiles = h.div_ceil(ROWS);
    let ptr = SendPtr(out.as_mut_ptr());
    (0..nd.div_ceil(SLICES) * tiles).into_par_iter().for_each(|job| {
        let (i0, oy) = (job / tiles * SLICES, job % tiles * ROWS);
        let p = ptr;
        // SAFETY: per the caller's promise; this job writes slices i0.. and rows oy.. only.
        unsafe {
            match nd - i0 {
                1 => tile::<1>(y, wt, i0, oy, p.0),
                2 => tile::<2>(y, wt, i0, oy, p.0),
                3 => tile::<3>(y, wt, i0, oy, p.0),
                _ => tile::<SLICES>(y, wt, i0, oy, p.0),
            }
        }
    });
}

/// Output slices `i0..i0 + K`, rows `oy..oy + ROWS` (those inside).
// Registers are indexed by slice and row on purpose: the loops unroll into fixed names.
#[allow(clippy::needless_range_loop)]
#[target_feature(enable = "avx512f")]
unsafe fn tile<const K: usize>(y: &Padded, wt: &[f32; 216], i0: usize, oy: usize, out: *mut f32) {
    use std::arch::x86_64::*;
    let (h, w, stride) = (y.h, y.w, y.stride);
    let data = y.data.as_ptr();
    let slice = 8 * y.plane_len();
    let valid = (h - oy).min(ROWS);
    for x0 in (0..w).step_by(LANES) {
        let n = (w - x0).min(LANES);
        let mask: __mmask16 = if n >= LANES { 0xffff } else { (1u16 << n) - 1 };
        let mut acc = [[_mm512_setzero_ps(); ROWS]; K];
        for c in 0..8 {
            let base = data.add(y.plane_offset(i0 * 8 + c) + oy * stride + x0);
            // As in `conv`'s tiles: these rows are too many streams for the hardware prefetcher.
            for js in 0..K + 2 {
                for r in 0..ROWS + 2 {
                    let ahead = base.wrapping_add(js * slice + r * stride + 4 * LANES);
                    _mm_prefetch::<_MM_HINT_T0>(ahead as *const i8);
                }
            }
            for ky in 0..3 {
                let rows: [*const f32; ROWS] = std::array::from_fn(|r| base.add((ky + r) * stride));
                for kx in 0..3 {
                    for js in 0..K + 2 {
                        // Padded row oy + ky + r, column x0 + kx of y slice i0 + js: a tap of
                        // output (oy + r, x0) of the slices i0 + k with depth tap js - k.
                        let v: [__m512; ROWS] =
                            std::array::from_fn(|r| _mm512_loadu_ps(rows[r].add(js * slice + kx)));
                        for k in 0..K {
                            if js >= k && js - k < 3 {
                                let wv =
                                    _mm512_set1_ps(*wt.get_unchecked(c * 27 + (js - k) * 9 + ky * 3 + kx));
                                for r in 0..ROWS {
                                    acc[k][r] = _mm512_fmadd_ps(wv, v[r], acc[k][r]);
                                }
                            }
                        }
                    }
                }
            }
        }
        for (k, rows) in acc.iter().enumerate() {
            for (r, a) in rows.iter().enumerate().take(valid) {
                _mm512_mask_storeu_ps(out.add(((i0 + k) * h + oy + r) * w + x0), mask, *a);
            }
        }
    }
}
