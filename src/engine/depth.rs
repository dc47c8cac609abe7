//! Spec section 4: the soft-argmax depth and the four-hypothesis confidence of a stage, from
//! its 3D U-Net's logits and hypotheses.

use ndarray::Array2;
use rayon::prelude::*;

use crate::error::{Error, Result};

/// Soft-argmax depth and the four-hypothesis confidence (spec section 4) from the U-Net's
/// logits `[D, H, W]` and the hypotheses `[D, H, W]`.
pub(crate) fn depth_and_confidence(
    logits: &[f32],
    hyp: &[f32],
    d: usize,
    h: usize,
    w: usize,
) -> Result<(Array2<f32>, Array2<f32>)> {
    let hw = h * w;
    if logits.len() != d * hw || hyp.len() != d * hw || d == 0 {
        return Err(Error::Shape(format!(
            "depth from {} logits and {} hypotheses; [D={d}, H={h}, W={w}] needs {} each",
            logits.len(),
            hyp.len(),
            d * hw
        )));
    }
    let mut depth = vec![0f32; hw];
    let mut conf = vec![0f32; hw];
    const BLOCK: usize = 256;
    depth.par_chunks_mut(BLOCK).zip(conf.par_chunks_mut(BLOCK)).enumerate().for_each_init(
        || vec![0f32; (d + 4) * BLOCK],
        |scratch, (b, (dep, cf))| with_simd!(softmax_block(logits, hyp, d, hw, b * BLOCK, dep, cf, scratch)),
    );
    let depth = Array2::from_shape_vec((h, w), depth).map_err(|e| Error::Shape(e.to_string()))?;
    let conf = Array2::from_shape_vec((h, w), conf).map_err(|e| Error::Shape(e.to_string()))?;
    Ok((depth, conf))
}

/// [`depth_and_confidence`] of the pixels from `p0` on (`dep.len()` of them), each step a loop
/// over the block's pixels so that it vectorises; per pixel the sums run in hypothesis order.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn softmax_block(
    logits: &[f32],
    hyp: &[f32],
    d: usize,
    hw: usize,
    p0: usize,
    dep: &mut [f32],
    cf: &mut [f32],
    scratch: &mut [f32],
) {
    let n = dep.len();
    let (prob, rest) = scratch.split_at_mut(d * n);
    let (m, rest) = rest.split_at_mut(n);
    let (z, rest) = rest.split_at_mut(n);
    let (ks, _) = rest.split_at_mut(n);
    let row = |k: usize| &logits[k * hw + p0..k * hw + p0 + n];
    m.fill(f32::NEG_INFINITY);
    for k in 0..d {
        for (a, &l) in m.iter_mut().zip(row(k)) {
            *a = a.max(l);
        }
    }
    z.fill(0.0);
    for k in 0..d {
        let (pr, l) = (&mut prob[k * n..(k + 1) * n], row(k));
        for i in 0..n {
            pr[i] = crate::native::simd::exp(l[i] - m[i]);
            z[i] += pr[i];
        }
    }
    dep.fill(0.0);
    ks.fill(0.0);
    for k in 0..d {
        let (pr, hy) = (&mut prob[k * n..(k + 1) * n], &hyp[k * hw + p0..k * hw + p0 + n]);
        for i in 0..n {
            pr[i] /= z[i];
            dep[i] += pr[i] * hy[i];
            ks[i] += pr[i] * k as f32;
        }
    }
    for (i, c) in cf.iter_mut().enumerate() {
        let j = (ks[i].floor().max(0.0) as usize).min(d - 1);
        let (lo, hi) = (j.saturating_sub(1), (j + 2).min(d - 1));
        *c = (lo..=hi).map(|k| prob[k * n + i]).sum();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Spec section 4's depth and confidence, per pixel in f64.
    fn naive(logits: &[f32], hyp: &[f32], d: usize, hw: usize) -> (Vec<f32>, Vec<f32>) {
        (0..hw)
            .map(|p| {
                let l: Vec<f64> = (0..d).map(|k| f64::from(logits[k * hw + p])).collect();
                let m = l.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = l.iter().map(|v| (v - m).exp()).collect();
                let z: f64 = e.iter().sum();
                let pr: Vec<f64> = e.iter().map(|v| v / z).collect();
                let depth: f64 = (0..d).map(|k| pr[k] * f64::from(hyp[k * hw + p])).sum();
                let idx: f64 = (0..d).map(|k| pr[k] * k as f64).sum();
                let j = (idx.floor().max(0.0) as usize).min(d - 1);
                let conf: f64 = (j.saturating_sub(1)..=(j + 2).min(d - 1)).map(|k| pr[k]).sum();
                (depth as f32, conf as f32)
            })
            .unzip()
    }

    #[test]
    fn depth_and_confidence_match_the_definition() {
        // 300 pixels: one whole block of 256 and a partial one.
        for (d, h, w) in [(8, 15, 20), (3, 1, 7), (48, 2, 150)] {
            let hw = h * w;
            let logits: Vec<f32> = (0..d * hw).map(|i| ((i * 7919 % 1000) as f32 / 50.0) - 10.0).collect();
            let hyp: Vec<f32> =
                (0..d * hw).map(|i| 400.0 + (i / hw) as f32 * 2.5 + (i % 13) as f32).collect();
            let (dep, conf) = depth_and_confidence(&logits, &hyp, d, h, w).unwrap();
            let (want_d, want_c) = naive(&logits, &hyp, d, hw);
            for p in 0..hw {
                let (y, x) = (p / w, p % w);
                assert!(
                    (dep[[y, x]] - want_d[p]).abs() < 1e-3,
                    "D={d} pixel {p}: depth {} vs {}",
                    dep[[y, x]],
                    want_d[p]
                );
                assert!((conf[[y, x]] - want_c[p]).abs() < 1e-5, "D={d} pixel {p}: confidence");
            }
        }
        assert!(depth_and_confidence(&[0.0; 5], &[0.0; 6], 1, 1, 5).is_err());
    }
}
