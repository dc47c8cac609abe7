//! The head computed voxel-major, the eight channels of a voxel eight scalar lanes: the portable
//! level's path. Its AVX2 variant (one vector per voxel) was the path of CPUs without AVX-512
//! before the planar kernels ran on AVX2; it measured 1.5-3x slower than them (`head_speed`) and
//! stays for that comparison.

use rayon::prelude::*;

use super::TAPS;
use crate::native::Isa;

/// The head's weights per kernel tap.
pub(super) struct Weights {
    /// Per kernel tap `(kd, kh, kw)` and input channel, the 8 output channels.
    deconv: Vec<[f32; 8]>,
    scale: [f32; 8],
    shift: [f32; 8],
    /// Per kernel tap, the 8 input channels of `prob`.
    prob: Vec<[f32; 8]>,
}

impl Weights {
    /// From the flat layout [`super::HeadWeights::from_flat`] checked the length of.
    pub(super) fn from_flat(h: &[f32]) -> Self {
        let n1 = 16 * 8 * 27;
        let mut deconv = vec![[0f32; 8]; 27 * 16];
        for ci in 0..16 {
            for co in 0..8 {
                for t in 0..27 {
                    deconv[t * 16 + ci][co] = h[(ci * 8 + co) * 27 + t];
                }
            }
        }
        let mut scale = [0f32; 8];
        let mut shift = [0f32; 8];
        scale.copy_from_slice(&h[n1..n1 + 8]);
        shift.copy_from_slice(&h[n1 + 8..n1 + 16]);
        let mut prob = vec![[0f32; 8]; 27];
        for ci in 0..8 {
            for (t, p) in prob.iter_mut().enumerate() {
                p[ci] = h[n1 + 16 + ci * 27 + t];
            }
        }
        Self { deconv, scale, shift, prob }
    }
}

struct Dims {
    d: usize,
    h: usize,
    w: usize,
}

#[inline(always)]
fn deconv_row(
    z: &[f32],
    wt: &Weights,
    skip: &[f32],
    dims: &Dims,
    od: usize,
    oh: usize,
    out: &mut [[f32; 8]],
) {
    let (d, h, w) = (dims.d, dims.h, dims.w);
    let (h2, w2) = (h / 2 + 1, w / 2 + 1);
    let plane = d * h * w;
    for (ow, o) in out.iter_mut().enumerate() {
        let mut acc = [0f32; 8];
        for &(jd, kd) in TAPS[od & 1] {
            for &(jh, kh) in TAPS[oh & 1] {
                for &(jw, kw) in TAPS[ow & 1] {
                    let zi = (((od / 2 + jd) * h2 + oh / 2 + jh) * w2 + ow / 2 + jw) * 16;
                    let zin = &z[zi..zi + 16];
                    let wk = &wt.deconv[((kd * 3 + kh) * 3 + kw) * 16..][..16];
                    for (zv, wv) in zin.iter().zip(wk) {
                        for c in 0..8 {
                            acc[c] += zv * wv[c];
                        }
                    }
                }
            }
        }
        let v = (od * h + oh) * w + ow;
        for c in 0..8 {
            o[c] = (acc[c] * wt.scale[c] + wt.shift[c]).max(0.0) + skip[c * plane + v];
        }
    }
}

#[inline(always)]
fn prob_row(yp: &[[f32; 8]], wt: &Weights, dims: &Dims, od: usize, oh: usize, out: &mut [f32]) {
    let (h, w) = (dims.h, dims.w);
    let (hp, wp) = (h + 2, w + 2);
    for (ow, o) in out.iter_mut().enumerate() {
        let mut acc = [0f32; 8];
        for kd in 0..3 {
            for kh in 0..3 {
                let base = ((od + kd) * hp + oh + kh) * wp + ow;
                for kw in 0..3 {
                    let y = &yp[base + kw];
                    let p = &wt.prob[(kd * 3 + kh) * 3 + kw];
                    for c in 0..8 {
                        acc[c] += p[c] * y[c];
                    }
                }
            }
        }
        *o = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    }
}

/// [`deconv_row`] with AVX2 + FMA: the eight output channels of a voxel are one vector.
///
/// # Safety
/// The CPU supports AVX2 and FMA; the buffers have the sizes [`logits`] checks.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn deconv_row_avx2(
    z: &[f32],
    wt: &Weights,
    skip: &[f32],
    dims: &Dims,
    od: usize,
    oh: usize,
    out: &mut [[f32; 8]],
) {
    use std::arch::x86_64::*;
    let (d, h, w) = (dims.d, dims.h, dims.w);
    let (h2, w2) = (h / 2 + 1, w / 2 + 1);
    let plane = d * h * w;
    let zp = z.as_ptr();
    let wp = wt.deconv.as_ptr() as *const f32;
    let scale = _mm256_loadu_ps(wt.scale.as_ptr());
    let shift = _mm256_loadu_ps(wt.shift.as_ptr());
    let zero = _mm256_setzero_ps();
    let v0 = (od * h + oh) * w;
    let sk = skip.as_ptr().add(v0);
    let idx = _mm256_setr_epi32(
        0,
        plane as i32,
        2 * plane as i32,
        3 * plane as i32,
        4 * plane as i32,
        5 * plane as i32,
        6 * plane as i32,
        7 * plane as i32,
    );
    for (ow, o) in out.iter_mut().enumerate() {
        let mut acc = _mm256_setzero_ps();
        for &(jd, kd) in TAPS[od & 1] {
            for &(jh, kh) in TAPS[oh & 1] {
                for &(jw, kw) in TAPS[ow & 1] {
                    let zi = zp.add((((od / 2 + jd) * h2 + oh / 2 + jh) * w2 + ow / 2 + jw) * 16);
                    let wk = wp.add(((kd * 3 + kh) * 3 + kw) * 16 * 8);
                    for ci in 0..16 {
                        acc = _mm256_fmadd_ps(
                            _mm256_broadcast_ss(&*zi.add(ci)),
                            _mm256_loadu_ps(wk.add(ci * 8)),
                            acc,
                        );
                    }
                }
            }
        }
        let y = _mm256_max_ps(_mm256_fmadd_ps(acc, scale, shift), zero);
        let s = _mm256_i32gather_ps::<4>(sk.add(ow), idx);
        _mm256_storeu_ps(o.as_mut_ptr(), _mm256_add_ps(y, s));
    }
}

/// [`prob_row`] with AVX2 + FMA.
///
/// # Safety
/// As [`deconv_row_avx2`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn prob_row_avx2(yp: &[[f32; 8]], wt: &Weights, dims: &Dims, od: usize, oh: usize, out: &mut [f32]) {
    use std::arch::x86_64::*;
    let (h, w) = (dims.h, dims.w);
    let (hp, wp) = (h + 2, w + 2);
    let y = yp.as_ptr() as *const f32;
    let mut p = [_mm256_setzero_ps(); 27];
    for (t, v) in p.iter_mut().enumerate() {
        *v = _mm256_loadu_ps(wt.prob[t].as_ptr());
    }
    for (ow, o) in out.iter_mut().enumerate() {
        let mut acc = _mm256_setzero_ps();
        for kd in 0..3 {
            for kh in 0..3 {
                let base = y.add((((od + kd) * hp + oh + kh) * wp + ow) * 8);
                for kw in 0..3 {
                    acc = _mm256_fmadd_ps(p[(kd * 3 + kh) * 3 + kw], _mm256_loadu_ps(base.add(kw * 8)), acc);
                }
            }
        }
        let s = _mm_add_ps(_mm256_castps256_ps128(acc), _mm256_extractf128_ps(acc, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        *o = _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps(s, s, 1)));
    }
}

/// [`super::logits`] voxel by voxel, with AVX2 + FMA unless `isa` is the portable level (shapes
/// checked by the caller).
#[allow(clippy::too_many_arguments)]
pub(super) fn logits(
    skip: &[f32],
    coarse: &[f32],
    d: usize,
    h: usize,
    w: usize,
    wt: &Weights,
    chunk: usize,
    isa: Isa,
) -> Vec<f32> {
    let dims = Dims { d, h, w };
    // Both vector levels have AVX2 and FMA.
    let avx2 = isa.is_vector();
    // The coarse volume voxel-major, with a zero far border for the taps past its end.
    let (d2, h2, w2) = (d / 2, h / 2, w / 2);
    let cplane = d2 * h2 * w2;
    let mut z = vec![0f32; (d2 + 1) * (h2 + 1) * (w2 + 1) * 16];
    z.par_chunks_mut((h2 + 1) * (w2 + 1) * 16).take(d2).enumerate().for_each(|(id, sl)| {
        for ih in 0..h2 {
            for iw in 0..w2 {
                let o = (ih * (w2 + 1) + iw) * 16;
                for ci in 0..16 {
                    sl[o + ci] = coarse[ci * cplane + (id * h2 + ih) * w2 + iw];
                }
            }
        }
    });
    // skip + ReLU(BN(deconv)) with a one-voxel zero border for `prob`, `chunk` output
    // hypotheses at a time (with their neighbours).
    let (hp, wp) = (h + 2, w + 2);
    let mut logits = vec![0f32; d * h * w];
    let chunk = chunk.clamp(1, d);
    // One buffer for every chunk (fresh ones would be fresh pages each time). Its border
    // columns are never written; border rows and slices are zeroed where a chunk has them.
    let mut yp_all = vec![[0f32; 8]; (chunk + 2) * hp * wp];
    for (ci, lg) in logits.chunks_mut(chunk * h * w).enumerate() {
        let d0 = ci * chunk;
        let nd = lg.len() / (h * w);
        // Slice j of `yp` is output hypothesis d0 - 1 + j.
        let yp = &mut yp_all[..(nd + 2) * hp * wp];
        yp.par_chunks_mut(wp).enumerate().for_each(|(r, row)| {
            let (j, hh) = (r / hp, r % hp);
            let dd = d0 + j;
            if dd == 0 || dd > d || hh == 0 || hh > h {
                row.fill([0.0; 8]);
                return;
            }
            let out = &mut row[1..=w];
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: the CPU supports AVX2 and FMA (an `Isa` of a vector level exists).
                unsafe { deconv_row_avx2(&z, wt, skip, &dims, dd - 1, hh - 1, out) };
                return;
            }
            let _ = avx2;
            deconv_row(&z, wt, skip, &dims, dd - 1, hh - 1, out);
        });
        lg.par_chunks_mut(w).enumerate().for_each(|(r, out)| {
            let (od, oh) = (r / h, r % h);
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: as above.
                unsafe { prob_row_avx2(yp, wt, &dims, od, oh, out) };
                return;
            }
            prob_row(yp, wt, &dims, od, oh, out);
        });
    }
    logits
}
