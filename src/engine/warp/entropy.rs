//! The similarity entropy of each pair (spec section 4, the visibility network's input), computed
//! while warping: per reference pixel, the softmax entropy of its correlation with the warped
//! source over the hypotheses, nothing stored.

use ndarray::ArrayView3;
use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
use super::avx2;
use super::{check_hyp, dot, sample, taps, Isa, PaddedPixels, WarpMatrix};
use crate::error::{Error, Result};

/// Entropy `-sum_D p log p` of `softmax_D(sims)` with `log p` the log-softmax (as torch forms it);
/// `sims` is overwritten.
#[inline(always)]
pub(super) fn entropy_of(sims: &mut [f32]) -> f32 {
    let m = sims.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut z = 0f32;
    for s in sims.iter_mut() {
        *s -= m;
        z += s.exp();
    }
    let lz = z.ln();
    let inv = 1.0 / z;
    let mut e = 0f32;
    for s in sims.iter() {
        let lp = s - lz;
        e -= (s.exp() * inv) * lp;
    }
    e
}

pub(super) struct EntropyJob<'a> {
    pub(super) src: &'a [f32],
    pub(super) refp: &'a [f32],
    pub(super) m: &'a WarpMatrix,
    pub(super) hyp: &'a [f32],
    pub(super) d: usize,
    pub(super) h: usize,
    pub(super) w: usize,
    pub(super) hs: usize,
    pub(super) ws: usize,
}

#[inline(always)]
pub(super) fn entropy_rows_impl<const C: usize>(
    job: &EntropyJob<'_>,
    y0: usize,
    out: &mut [f32],
    sims: &mut Vec<f32>,
) {
    let (d, h, w) = (job.d, job.h, job.w);
    let row = (job.ws + 2) * C;
    let m = &job.m.rot;
    let tr = &job.m.trans;
    sims.resize(d, 0.0);
    for (i, o) in out.iter_mut().enumerate() {
        let (x, y) = ((i % w) as f32, (y0 + i / w) as f32);
        let p = y0 * w + i;
        let r0 = m[0][0] * x + m[0][1] * y + m[0][2];
        let r1 = m[1][0] * x + m[1][1] * y + m[1][2];
        let r2 = m[2][0] * x + m[2][1] * y + m[2][2];
        let rf = &job.refp[p * C..p * C + C];
        for (k, s) in sims.iter_mut().enumerate() {
            let dep = job.hyp[k * h * w + p];
            let z = r2 * dep + tr[2] + 1e-6;
            let t = taps((r0 * dep + tr[0]) / z, (r1 * dep + tr[1]) / z, job.ws, job.hs);
            *s = dot::<C>(rf, &sample::<C>(job.src, row, &t));
        }
        *o = entropy_of(sims);
    }
}

pub(super) fn entropy_rows_dyn(
    job: &EntropyJob<'_>,
    c: usize,
    y0: usize,
    out: &mut [f32],
    sims: &mut Vec<f32>,
) {
    let (d, h, w) = (job.d, job.h, job.w);
    let row = (job.ws + 2) * c;
    sims.resize(d, 0.0);
    for (i, o) in out.iter_mut().enumerate() {
        let (x, y) = ((i % w) as f32, (y0 + i / w) as f32);
        let p = y0 * w + i;
        let rf = &job.refp[p * c..p * c + c];
        for (k, s) in sims.iter_mut().enumerate() {
            let (px, py) = job.m.project(x, y, job.hyp[k * h * w + p]);
            let t = taps(px, py, job.ws, job.hs);
            let b = t.base as usize * c;
            let mut acc = 0f32;
            for (ch, r) in rf.iter().enumerate() {
                let v = t.wt[0] * job.src[b + ch]
                    + t.wt[1] * job.src[b + c + ch]
                    + t.wt[2] * job.src[b + row + ch]
                    + t.wt[3] * job.src[b + row + c + ch];
                acc += r * v;
            }
            *s = acc;
        }
        *o = entropy_of(sims);
    }
}

pub(super) fn entropy_rows(
    job: &EntropyJob<'_>,
    c: usize,
    y0: usize,
    out: &mut [f32],
    sims: &mut Vec<f32>,
    isa: Isa,
) {
    macro_rules! go {
        ($c:literal) => {{
            #[cfg(target_arch = "x86_64")]
            if isa == Isa::Avx2 {
                // SAFETY: the CPU supports AVX2 and FMA (checked by `Isa::detect`).
                unsafe { avx2::entropy_rows::<$c>(job, y0, out, sims) };
                return;
            }
            let _ = isa;
            entropy_rows_impl::<$c>(job, y0, out, sims)
        }};
    }
    match c {
        8 => go!(8),
        16 => go!(16),
        32 => go!(32),
        _ => entropy_rows_dyn(job, c, y0, out, sims),
    }
}

/// Per reference pixel, the entropy over the hypotheses of the softmax of the similarity
/// `sum_C ref * warp(src)` (spec section 4): `src` is the source's padded map, `ref_pixels` the
/// reference's `[H * W][C]` features, `hyp` `[D, H, W]`. Writes `H * W` values into `out`.
pub fn pair_entropy(
    src: &PaddedPixels,
    ref_pixels: &[f32],
    m: &WarpMatrix,
    hyp: ArrayView3<f32>,
    out: &mut [f32],
) -> Result<()> {
    pair_entropy_with(src, ref_pixels, m, hyp, out, Isa::detect())
}

pub(super) fn pair_entropy_with(
    src: &PaddedPixels,
    ref_pixels: &[f32],
    m: &WarpMatrix,
    hyp: ArrayView3<f32>,
    out: &mut [f32],
    isa: Isa,
) -> Result<()> {
    let (d, h, w) = hyp.dim();
    let c = src.channels;
    if ref_pixels.len() != h * w * c || out.len() != h * w {
        return Err(Error::Shape(format!(
            "pair entropy: reference holds {} values and the output {}; [C={c}, H={h}, W={w}] needs {} and {}",
            ref_pixels.len(),
            out.len(),
            h * w * c,
            h * w
        )));
    }
    if d == 0 || h * w == 0 {
        out.fill(0.0);
        return Ok(());
    }
    let hyp_std = hyp.as_standard_layout();
    let hyp_view = hyp_std.view();
    let hyp = check_hyp(&hyp_view, h, w)?;
    let job = EntropyJob { src: &src.data, refp: ref_pixels, m, hyp, d, h, w, hs: src.height, ws: src.width };
    let rows = (256 / w).clamp(1, h);
    out.par_chunks_mut(rows * w).enumerate().for_each_init(Vec::new, |sims, (b, o)| {
        entropy_rows(&job, c, b * rows, o, sims, isa);
    });
    Ok(())
}
