//! The inner tile of [`super::conv`]: `rows x group` accumulators of output pixels, each input
//! load feeding the group's channels and each broadcast weight the rows. One generic kernel
//! ([`simd`]) serves both vector widths: AVX-512 takes a whole group at once (up to 24 of its 32
//! registers), AVX2 (16 registers) tiles of two rows ([`AVX2_ROWS`]), the group in sub-groups of
//! at most 6 channels (12 accumulators), and each 16-pixel block as two 8-lane halves. Every output value sees the same fused multiply-adds in
//! the same order at either width, so the two agree bit for bit.

use super::{ConvInput, LANES, MAX_GROUP, MAX_ROWS};

/// One group of output channels on `rows` rows (`valid` of them inside the output), with weights
/// `W`: `f32`, or pairs of bf16 for [`super::bf16`]'s tiles.
pub(super) struct Tile<'a, W = f32> {
    pub(super) input: &'a ConvInput<'a>,
    /// The input planes of this pass and their weights (a chunk of all of them, see `conv`).
    pub(super) planes: &'a [usize],
    pub(super) kh: usize,
    pub(super) kw: usize,
    /// `[plane][ky][kx][channel of the group]` (bf16: `[pair of planes][ky][kx][channel]`).
    pub(super) weights: &'a [W],
    pub(super) bias: &'a [f32],
    /// First pass: start from the bias; later passes continue from the stored partial sums.
    pub(super) first: bool,
    /// Last pass: apply the ReLU (if any).
    pub(super) relu: bool,
    pub(super) y: usize,
    pub(super) rows: usize,
    pub(super) valid: usize,
    pub(super) out: *mut f32,
    pub(super) oplanes: &'a [usize],
    pub(super) ostride: usize,
}

impl Tile<'_, f32> {
    /// Portable version of the vector tiles (not bit-identical to them: no fused multiply-add).
    ///
    /// # Safety
    /// As [`super::conv_with`] checks: every tap and whole vector in bounds, `out` valid for
    /// the tile's pixels, which no other tile writes.
    pub(super) unsafe fn scalar(&self, x0: usize, n: usize) {
        let g = self.bias.len();
        let inp = self.input;
        let mut acc = [[[0f32; LANES]; MAX_GROUP]; MAX_ROWS];
        for (r, rows) in acc.iter_mut().enumerate().take(self.valid) {
            for (o, a) in rows.iter_mut().enumerate().take(g) {
                if self.first {
                    *a = [self.bias[o]; LANES];
                } else {
                    let src = self.out.add(self.oplanes[o] + (self.y + r) * self.ostride + x0);
                    std::ptr::copy_nonoverlapping(src, a.as_mut_ptr(), n);
                }
            }
        }
        let mut wi = 0;
        for &pl in self.planes {
            let base = pl + (self.y + inp.origin) * inp.stride + x0 + inp.origin;
            for ky in 0..self.kh {
                for kx in 0..self.kw {
                    for (r, rows) in acc.iter_mut().enumerate().take(self.valid) {
                        let s = &inp.data[base + (ky + r) * inp.stride + kx..][..LANES];
                        for (o, a) in rows.iter_mut().enumerate().take(g) {
                            let wv = self.weights[wi + o];
                            for l in 0..LANES {
                                a[l] += wv * s[l];
                            }
                        }
                    }
                    wi += g;
                }
            }
        }
        for (r, rows) in acc.iter_mut().enumerate().take(self.valid) {
            for (o, a) in rows.iter_mut().enumerate().take(g) {
                if self.relu {
                    a.iter_mut().for_each(|v| *v = v.max(0.0));
                }
                let dst = self.out.add(self.oplanes[o] + (self.y + r) * self.ostride + x0);
                std::ptr::copy_nonoverlapping(a.as_ptr(), dst, n);
            }
        }
    }
}

/// Rows of every AVX2 tile, whatever the plan's (measured: three rows of four channels left too
/// few registers and ran 10-25 % slower than two rows of six).
pub(super) const AVX2_ROWS: usize = 2;

#[cfg(target_arch = "x86_64")]
pub(super) mod simd {
    use super::{Tile, AVX2_ROWS, LANES};
    use crate::native::vector::{Vector, V256, V512};

    /// How far ahead of a tile its rows are prefetched, in values.
    const PREFETCH: usize = 4 * LANES;

    /// The 16-pixel block at `x0` (`n` valid) with AVX-512.
    ///
    /// # Safety
    /// The CPU has AVX-512F; as [`Tile::scalar`].
    pub(in crate::native::conv) unsafe fn avx512(t: &Tile<'_>, x0: usize, n: usize) {
        macro_rules! go {
            ($($r:literal: $($g:literal)*;)*) => {
                match (t.rows, t.bias.len()) {
                    $($(($r, $g) => tile512::<$r, $g>(t, x0, n),)*)*
                    _ => t.scalar(x0, n),
                }
            };
        }
        go!(2: 1 2 3 4 5 6 7 8 9 10 11 12; 3: 1 2 3 4 5 6 7 8; 4: 1 2 3 4 5 6;)
    }

    #[target_feature(enable = "avx512f")]
    unsafe fn tile512<const R: usize, const G: usize>(t: &Tile<'_>, x0: usize, n: usize) {
        tile::<V512, R, G>(t, x0, n, 0, true)
    }

    /// Most channels of an AVX2 tile: 12 accumulators of its 16 registers, the rest hold the
    /// two rows' inputs and a broadcast weight.
    const AVX2_GROUP: usize = 6;

    /// The 16-pixel block at `x0` (`n` valid) with AVX2 + FMA, [`AVX2_ROWS`] rows: two 8-lane
    /// halves, the group in sub-groups of at most [`AVX2_GROUP`] channels.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; as [`Tile::scalar`].
    pub(in crate::native::conv) unsafe fn avx2(t: &Tile<'_>, x0: usize, n: usize) {
        debug_assert_eq!(t.rows, AVX2_ROWS);
        let g = t.bias.len();
        let parts = g.div_ceil(AVX2_GROUP);
        for half in 0..n.div_ceil(V256::LANES) {
            let (x, m) = (x0 + half * V256::LANES, (n - half * V256::LANES).min(V256::LANES));
            for p in 0..parts {
                let (g0, g1) = (p * g / parts, (p + 1) * g / parts);
                // Only the first pass over the rows prefetches: the others find them in L1.
                let pf = half == 0 && p == 0;
                macro_rules! go {
                    ($($r:literal: $($g:literal)*;)*) => {
                        match (t.rows, g1 - g0) {
                            $($(($r, $g) => tile256::<$r, $g>(t, x, m, g0, pf),)*)*
                            _ => unreachable!("tile of {} rows x {} channels", t.rows, g1 - g0),
                        }
                    };
                }
                go!(2: 1 2 3 4 5 6;)
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile256<const R: usize, const G: usize>(
        t: &Tile<'_>,
        x0: usize,
        n: usize,
        g0: usize,
        pf: bool,
    ) {
        tile::<V256, R, G>(t, x0, n, g0, pf)
    }

    /// Channels `g0..g0 + G` of the tile's group, on `V::LANES` pixels from `x0` (`n` valid).
    // Registers are indexed by row and channel on purpose: the loops unroll into fixed names.
    #[allow(clippy::needless_range_loop)]
    #[inline(always)]
    unsafe fn tile<V: Vector, const R: usize, const G: usize>(
        t: &Tile<'_>,
        x0: usize,
        n: usize,
        g0: usize,
        prefetch: bool,
    ) {
        let inp = t.input;
        let data = inp.data.as_ptr();
        let stride = inp.stride;
        // Weights of one tap: the whole group's, of which this tile takes G from g0.
        let gs = t.bias.len();
        let mut acc = [[V::zero(); G]; R];
        for (r, row) in acc.iter_mut().enumerate() {
            for (o, a) in row.iter_mut().enumerate() {
                *a = if t.first {
                    V::splat(*t.bias.get_unchecked(g0 + o))
                } else if r < t.valid {
                    V::load_n(t.out.add(t.oplanes[g0 + o] + (t.y + r) * t.ostride + x0), n)
                } else {
                    V::zero()
                };
            }
        }
        let mut wp = t.weights.as_ptr().add(g0);
        for &pl in t.planes {
            let base = data.add(pl + (t.y + inp.origin) * stride + x0 + inp.origin);
            // The rows of many planes are more streams than the hardware prefetcher follows:
            // fetch each row's data a few vectors ahead (a prefetch never faults).
            if prefetch {
                for r in 0..R + t.kh - 1 {
                    V::prefetch(base.wrapping_add(r * stride + PREFETCH));
                }
            }
            for ky in 0..t.kh {
                let r0 = base.add(ky * stride);
                for kx in 0..t.kw {
                    let v: [V::R; R] = std::array::from_fn(|r| V::load(r0.add(r * stride + kx)));
                    for o in 0..G {
                        let wv = V::splat(*wp.add(o));
                        for r in 0..R {
                            acc[r][o] = V::fmadd(wv, v[r], acc[r][o]);
                        }
                    }
                    wp = wp.add(gs);
                }
            }
        }
        let zero = V::zero();
        for (r, row) in acc.iter().enumerate().take(t.valid) {
            for (o, a) in row.iter().enumerate() {
                let dst = t.out.add(t.oplanes[g0 + o] + (t.y + r) * t.ostride + x0);
                let v = if t.relu { V::max(*a, zero) } else { *a };
                V::store_n(dst, n, v);
            }
        }
    }
}
