//! The bf16 tiles of [`super::conv`]: bf16 weights and inputs, fp32 accumulators, on
//! `VDPBF16PS` (AVX512_BF16), which multiplies pairs of bf16 and adds both products into one
//! fp32 lane. A pair is two consecutive input planes of the convolution (the weights are packed
//! as `[pair][ky][kx][channel]`, each `u32` the two planes' bf16 weights, the first in the low
//! half), so a lane stays one output pixel, as in the fp32 tiles ([`super::tile`]), with the same
//! `rows x group` accumulators and the same plan.
//!
//! The inputs stay fp32 in memory: each input row of a pair is converted once per tile
//! (`VCVTNE2PS2BF16` of 32 pixels of both planes, round to nearest even) and every tap's window
//! of 16 pixel pairs is one `VPERMT2W` of the two converted registers, so the tile loads and
//! converts `rows + kh - 1` rows per pair rather than one per tap.

use super::tile::Tile;
use super::LANES;

/// Most taps per row the windows reach (`16 + kw - 1` pixels fit two registers).
pub(super) const MAX_KW: usize = LANES;

/// `v` rounded to bf16 (nearest, ties to even) as `VCVTNE2PS2BF16` does: denormals become
/// signed zeros, NaNs stay (quiet) NaNs.
pub(crate) fn to_bf16(v: f32) -> u16 {
    let b = v.to_bits();
    if v.is_nan() {
        return ((b >> 16) | 0x40) as u16;
    }
    if b & 0x7f80_0000 == 0 {
        return ((b >> 16) & 0x8000) as u16;
    }
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// The value of bf16 bits `h`.
pub(crate) fn from_bf16(h: u16) -> f32 {
    f32::from_bits(u32::from(h) << 16)
}

/// fp32 weights packed `[plane][tap][g]` (one group of [`super::ConvWeights`]) as bf16 pairs
/// `[pair][tap][g]`; an odd last plane pairs with zero weights.
pub(super) fn pack_pairs(packed: &[f32], cin: usize, taps: usize, g: usize) -> Vec<u32> {
    let at = |i: usize, t: usize, o: usize| if i < cin { to_bf16(packed[(i * taps + t) * g + o]) } else { 0 };
    let mut out = Vec::with_capacity(cin.div_ceil(2) * taps * g);
    for p in 0..cin.div_ceil(2) {
        for t in 0..taps {
            for o in 0..g {
                out.push(u32::from(at(2 * p, t, o)) | u32::from(at(2 * p + 1, t, o)) << 16);
            }
        }
    }
    out
}

impl Tile<'_, u32> {
    /// Portable version of the bf16 tiles (the same bf16 products, accumulated in fp32 in its
    /// own order; for shapes outside the plan and for checks on CPUs without AVX512_BF16).
    ///
    /// # Safety
    /// As [`super::conv_with`] checks: every tap and whole vector in bounds, `out` valid for
    /// the tile's pixels, which no other tile writes.
    pub(super) unsafe fn scalar(&self, x0: usize, n: usize) {
        let g = self.bias.len();
        let inp = self.input;
        let (kh, kw) = (self.kh, self.kw);
        let mut acc = vec![[0f32; LANES]; self.valid * g];
        for r in 0..self.valid {
            for o in 0..g {
                let a = &mut acc[r * g + o];
                if self.first {
                    *a = [self.bias[o]; LANES];
                } else {
                    let src = self.out.add(self.oplanes[o] + (self.y + r) * self.ostride + x0);
                    std::ptr::copy_nonoverlapping(src, a.as_mut_ptr(), n);
                }
            }
        }
        let value = |pl: usize, r: usize, ky: usize, kx: usize, l: usize| {
            from_bf16(to_bf16(
                inp.data[pl + (self.y + inp.origin + ky + r) * inp.stride + x0 + inp.origin + kx + l],
            ))
        };
        for (p, pair) in self.planes.chunks(2).enumerate() {
            for ky in 0..kh {
                for kx in 0..kw {
                    for r in 0..self.valid {
                        for o in 0..g {
                            let wv = self.weights[((p * kh + ky) * kw + kx) * g + o];
                            let (w0, w1) = (from_bf16(wv as u16), from_bf16((wv >> 16) as u16));
                            let a = &mut acc[r * g + o];
                            for (l, v) in a.iter_mut().enumerate() {
                                let mut s = w0 * value(pair[0], r, ky, kx, l);
                                if let Some(&p1) = pair.get(1) {
                                    s += w1 * value(p1, r, ky, kx, l);
                                }
                                *v += s;
                            }
                        }
                    }
                }
            }
        }
        for r in 0..self.valid {
            for o in 0..g {
                let a = &mut acc[r * g + o];
                if self.relu {
                    a.iter_mut().for_each(|v| *v = v.max(0.0));
                }
                let dst = self.out.add(self.oplanes[o] + (self.y + r) * self.ostride + x0);
                std::ptr::copy_nonoverlapping(a.as_ptr(), dst, n);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(super) mod simd {
    use std::arch::x86_64::*;

    use super::{Tile, LANES, MAX_KW};

    /// How far ahead of a tile its rows are prefetched, in values (as the fp32 tiles).
    const PREFETCH: usize = 4 * LANES;

    /// Per tap `kx`, the `VPERMT2W` indices that take the window of pixel pairs `(a[l + kx],
    /// b[l + kx])`, lane `l`, from `lo = [a0..a15 b0..b15]` (indices 0-31) and
    /// `hi = [a16..a31 b16..b31]` (32-63).
    static WINDOWS: [[u16; 32]; MAX_KW] = windows();

    const fn windows() -> [[u16; 32]; MAX_KW] {
        let mut t = [[0u16; 32]; MAX_KW];
        let mut kx = 0;
        while kx < MAX_KW {
            let mut l = 0;
            while l < 16 {
                let i = (l + kx) as u16;
                t[kx][2 * l] = if i < 16 { i } else { i + 16 };
                t[kx][2 * l + 1] = if i < 16 { i + 16 } else { i + 32 };
                l += 1;
            }
            kx += 1;
        }
        t
    }

    /// The 16-pixel block at `x0` (`n` valid) with AVX512_BF16.
    ///
    /// # Safety
    /// The CPU has AVX-512 F and BW and AVX512_BF16; `t.kw <= MAX_KW`; as [`Tile::scalar`].
    pub(in crate::native::conv) unsafe fn avx512bf16(t: &Tile<'_, u32>, x0: usize, n: usize) {
        macro_rules! go {
            ($($r:literal: $($g:literal)*;)*) => {
                match (t.rows, t.bias.len()) {
                    $($(($r, $g) => tile::<$r, $g>(t, x0, n),)*)*
                    _ => t.scalar(x0, n),
                }
            };
        }
        go!(2: 1 2 3 4 5 6 7 8 9 10 11 12; 3: 1 2 3 4 5 6 7 8; 4: 1 2 3 4 5 6;)
    }

    /// `R` rows of `G` channels: per pair of planes, each of the `R + kh - 1` input rows is
    /// converted once and feeds every output row and tap it reaches.
    // Registers are indexed by row and channel on purpose: the loops unroll into fixed names.
    #[allow(clippy::needless_range_loop)]
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn tile<const R: usize, const G: usize>(t: &Tile<'_, u32>, x0: usize, n: usize) {
        let inp = t.input;
        let data = inp.data.as_ptr();
        let stride = inp.stride;
        let (kh, kw) = (t.kh, t.kw);
        let nmask: __mmask16 = ((1u32 << n) - 1) as __mmask16;
        let mut acc = [[_mm512_setzero_ps(); G]; R];
        for (r, row) in acc.iter_mut().enumerate() {
            for (o, a) in row.iter_mut().enumerate() {
                *a = if t.first {
                    _mm512_set1_ps(*t.bias.get_unchecked(o))
                } else if r < t.valid {
                    _mm512_maskz_loadu_ps(nmask, t.out.add(t.oplanes[o] + (t.y + r) * t.ostride + x0))
                } else {
                    _mm512_setzero_ps()
                };
            }
        }
        // The pixels past the 16 that the taps of a row reach.
        let tail: __mmask16 = ((1u32 << (kw - 1)) - 1) as __mmask16;
        let row0 = (t.y + inp.origin) * stride + x0 + inp.origin;
        let mut wp = t.weights.as_ptr();
        for pair in t.planes.chunks(2) {
            let a = data.add(pair[0] + row0);
            let b = pair.get(1).map(|&p| data.add(p + row0));
            for r in 0..R + kh - 1 {
                _mm_prefetch::<_MM_HINT_T0>(a.wrapping_add(r * stride + PREFETCH) as *const i8);
                if let Some(b) = b {
                    _mm_prefetch::<_MM_HINT_T0>(b.wrapping_add(r * stride + PREFETCH) as *const i8);
                }
            }
            for j in 0..R + kh - 1 {
                let (ra, zero) = (a.add(j * stride), _mm512_setzero_ps());
                let (b_lo, b_hi) = match b {
                    Some(b) => {
                        let rb = b.add(j * stride);
                        (_mm512_loadu_ps(rb), _mm512_maskz_loadu_ps(tail, rb.add(LANES)))
                    }
                    None => (zero, zero),
                };
                let lo: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(b_lo, _mm512_loadu_ps(ra)));
                let hi: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(
                    b_hi,
                    _mm512_maskz_loadu_ps(tail, ra.add(LANES)),
                ));
                for kx in 0..kw {
                    let ix = _mm512_loadu_si512(WINDOWS.get_unchecked(kx).as_ptr() as *const __m512i);
                    let win: __m512bh = std::mem::transmute(_mm512_permutex2var_epi16(lo, ix, hi));
                    for r in 0..R {
                        // Output row r takes input row j through tap row ky = j - r.
                        if j < r || j - r >= kh {
                            continue;
                        }
                        let w = wp.add(((j - r) * kw + kx) * G);
                        for o in 0..G {
                            let wv: __m512bh = std::mem::transmute(_mm512_set1_epi32(*w.add(o) as i32));
                            acc[r][o] = _mm512_dpbf16_ps(acc[r][o], win, wv);
                        }
                    }
                }
            }
            wp = wp.add(kh * kw * G);
        }
        let zero = _mm512_setzero_ps();
        for (r, row) in acc.iter().enumerate().take(t.valid) {
            for (o, a) in row.iter().enumerate() {
                let dst = t.out.add(t.oplanes[o] + (t.y + r) * t.ostride + x0);
                let v = if t.relu { _mm512_max_ps(*a, zero) } else { *a };
                _mm512_mask_storeu_ps(dst, nmask, v);
            }
        }
    }
}
