//! The depth-hypothesis schedule of the three cascade stages (spec sections 1 and 4).
//!
//! Arithmetic is f32 in the order of the published implementation so that the hypotheses match
//! its outputs bit for bit (checked against the fixture in `tests/geometry.rs`).

use ndarray::{Array2, Array3, ArrayView2};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::geometry::camera::DepthRange;

/// Default number of base hypotheses.
pub const DEFAULT_NUM_DEPTH: u32 = 192;

/// Hypotheses per stage in the published DTU configuration.
pub const DTU_NUM_HYPOTHESES: [usize; 3] = [48, 32, 8];

/// Interval ratios per stage in the published DTU configuration (`r_1` is unused).
pub const DTU_INTERVAL_RATIOS: [f32; 3] = [4.0, 1.5, 0.75];

/// The base hypotheses of a view: `depth_min + k * interval`, `k = 0..num`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaseRange {
    /// Nearest base hypothesis.
    pub depth_min: f64,
    /// Spacing after `interval_scale`.
    pub interval: f64,
    /// The last base hypothesis as the published code computes it (a float32 `arange`), e.g.
    /// 931.1488 for `425 2.5` with scale 1.06 where exact arithmetic gives 931.15.
    pub depth_max: f64,
    /// Number of base hypotheses.
    pub num: u32,
}

impl BaseRange {
    /// Base hypotheses from a cam-file depth range. With a 2-field depth line the interval is the
    /// file's; with 3 or 4 fields it is `(depth_max - depth_min) / numdepth`. Either is then
    /// multiplied by `interval_scale` (DTU 1.06, Tanks and Temples 1.0).
    pub fn from(range: &DepthRange, numdepth: u32, interval_scale: f64) -> Result<Self> {
        if numdepth == 0 {
            return Err(Error::InvalidOption {
                name: "numdepth",
                value: "0".into(),
                msg: "needs at least one base hypothesis (the published models use 192)".into(),
            });
        }
        if !(interval_scale.is_finite() && interval_scale > 0.0) {
            return Err(Error::InvalidOption {
                name: "interval_scale",
                value: interval_scale.to_string(),
                msg: "must be a positive number (DTU 1.06, Tanks and Temples 1.0)".into(),
            });
        }
        let raw = match (range.max, range.num) {
            (Some(max), Some(_)) => (max - range.min) / f64::from(numdepth),
            _ => range.interval,
        };
        let interval = raw * interval_scale;
        if !(interval.is_finite() && interval > 0.0 && range.min.is_finite()) {
            return Err(Error::Scene(format!(
                "depth range min {} interval {interval} is unusable; check the cam file's depth line",
                range.min
            )));
        }
        let mut b = BaseRange { depth_min: range.min, interval, depth_max: range.min, num: numdepth };
        b.depth_max = f64::from(*b.values().last().unwrap_or(&(range.min as f32)));
        Ok(b)
    }

    /// The base hypotheses in f32 as numpy's float32 `arange` fills them: the first two values are
    /// rounded to f32 and the rest are `v0 + k * (v1 - v0)` in f32.
    pub fn values(&self) -> Vec<f32> {
        let v0 = self.depth_min as f32;
        if self.num == 1 {
            return vec![v0];
        }
        let delta = (self.depth_min + self.interval) as f32 - v0;
        let mut v: Vec<f32> = (0..self.num).map(|k| v0 + k as f32 * delta).collect();
        v[1] = (self.depth_min + self.interval) as f32;
        v
    }

    /// The interval stages 2 and 3 scale by their ratio: the difference of the first two f32 base
    /// values, as the published code takes it from its hypothesis tensor.
    pub fn hypothesis_interval(&self) -> f32 {
        if self.num < 2 {
            return self.interval as f32;
        }
        (self.depth_min + self.interval) as f32 - self.depth_min as f32
    }

    /// `depth_min` as f32.
    pub fn min_f32(&self) -> f32 {
        self.depth_min as f32
    }

    /// `depth_max` as f32.
    pub fn max_f32(&self) -> f32 {
        self.depth_max as f32
    }
}

/// Stage 1: `num` hypotheses evenly spaced from `depth_min` to `depth_max` inclusive, the same at
/// every pixel of the `h x w` stage grid. Returns `[num, h, w]`.
pub fn stage1_hypotheses(base: &BaseRange, num: usize, h: usize, w: usize) -> Array3<f32> {
    let (lo, hi) = (base.min_f32(), base.max_f32());
    let step = if num > 1 { (hi - lo) / (num - 1) as f32 } else { 0.0 };
    Array3::from_shape_fn((num, h, w), |(k, _, _)| lo + k as f32 * step)
}

/// Stages 2 and 3: the previous stage's depth is upsampled to half resolution `half_h x half_w`
/// (bilinear, align_corners=False), `num` hypotheses `cur + (k - (num-1)/2) * ratio * interval` are
/// clamped to the base range and resized to the stage grid `out_h x out_w`. Returns `[num, out_h, out_w]`.
#[allow(clippy::too_many_arguments)]
pub fn refined_hypotheses(
    base: &BaseRange,
    prev_depth: ArrayView2<f32>,
    num: usize,
    ratio: f32,
    half_h: usize,
    half_w: usize,
    out_h: usize,
    out_w: usize,
) -> Result<Array3<f32>> {
    let cur = resize_bilinear_align_false(prev_depth, half_h, half_w);
    let iv = base.hypothesis_interval() * ratio;
    let (lo, hi) = (base.min_f32(), base.max_f32());
    // The published order: start = cur - half * iv, then start + k * iv.
    let half = ((num.max(1) - 1) / 2) as f32;
    let mut out = crate::limits::try_array(ndarray::Ix3(num, out_h, out_w), 0.0f32, || {
        format!("{num} depth hypotheses at {out_w}x{out_h}")
    })?;
    out.outer_iter_mut().into_par_iter().enumerate().for_each(|(k, mut plane)| {
        let hyp = cur.mapv(|c| ((c - half * iv) + k as f32 * iv).clamp(lo, hi));
        let hyp = if (half_h, half_w) == (out_h, out_w) {
            hyp
        } else {
            resize_bilinear_align_false(hyp.view(), out_h, out_w)
        };
        plane.assign(&hyp);
    });
    Ok(out)
}

/// Hypotheses of stage `stage` (1, 2 or 3) for a network input of `net_h x net_w` with the
/// published stage grids (`H/8`, `H/4`, `H/2`). `prev_depth` is required for stages 2 and 3.
pub fn stage_hypotheses(
    base: &BaseRange,
    stage: usize,
    prev_depth: Option<ArrayView2<f32>>,
    num: usize,
    ratio: f32,
    net_h: usize,
    net_w: usize,
) -> Result<Array3<f32>> {
    let shift = match stage {
        1 => 3,
        2 => 2,
        3 => 1,
        _ => {
            return Err(Error::InvalidOption {
                name: "stage",
                value: stage.to_string(),
                msg: "stages are 1, 2 and 3".into(),
            })
        }
    };
    let (h, w) = (net_h >> shift, net_w >> shift);
    if stage == 1 {
        return Ok(stage1_hypotheses(base, num, h, w));
    }
    let prev = prev_depth.ok_or_else(|| {
        Error::Shape(format!("stage {stage} hypotheses need the depth of stage {}", stage - 1))
    })?;
    refined_hypotheses(base, prev, num, ratio, net_h / 2, net_w / 2, h, w)
}

/// Bilinear resize with PyTorch `interpolate(..., mode="bilinear", align_corners=False)` semantics
/// on f32: `src = (dst + 0.5) * in / out - 0.5` (ratio in f32), negative sources clamped to 0, the
/// right neighbour clamped to the last pixel. Bit-exact with PyTorch's CPU kernel on FMA hardware.
pub fn resize_bilinear_align_false(img: ArrayView2<f32>, out_h: usize, out_w: usize) -> Array2<f32> {
    let (h, w) = img.dim();
    if h == 0 || w == 0 || out_h == 0 || out_w == 0 {
        return Array2::zeros((out_h, out_w));
    }
    let xt = torch_taps(w, out_w);
    let yt = torch_taps(h, out_h);
    let mut out = Array2::<f32>::zeros((out_h, out_w));
    out.outer_iter_mut().into_par_iter().enumerate().for_each(|(y, mut row)| {
        let (y0, y1, h0, h1) = yt[y];
        for (x, o) in row.iter_mut().enumerate() {
            let (x0, x1, w0, w1) = xt[x];
            // PyTorch's kernel evaluates `a * wa + b * wb` as fma(a, wa, b * wb) (compiled with FMA
            // contraction); mul_add reproduces its results bit for bit.
            let t0 = img[[y0, x0]].mul_add(w0, img[[y0, x1]] * w1);
            let t1 = img[[y1, x0]].mul_add(w0, img[[y1, x1]] * w1);
            *o = t0.mul_add(h0, t1 * h1);
        }
    });
    out
}

/// PyTorch's linear taps for align_corners=False: (i0, i1, lambda0, lambda1).
fn torch_taps(n_in: usize, n_out: usize) -> Vec<(usize, usize, f32, f32)> {
    let scale = n_in as f32 / n_out as f32;
    (0..n_out)
        .map(|d| {
            let src = (scale * (d as f32 + 0.5) - 0.5).max(0.0);
            let i0 = (src as usize).min(n_in - 1);
            let i1 = if i0 < n_in - 1 { i0 + 1 } else { i0 };
            let l1 = (src - i0 as f32).clamp(0.0, 1.0);
            (i0, i1, 1.0 - l1, l1)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dtu() -> BaseRange {
        let r = DepthRange { min: 425.0, interval: 2.5, max: None, num: None };
        BaseRange::from(&r, DEFAULT_NUM_DEPTH, 1.06).unwrap()
    }

    #[test]
    fn base_range_dtu() {
        let b = dtu();
        assert_eq!(b.depth_min, 425.0);
        assert!((b.interval - 2.65).abs() < 1e-12);
        assert_eq!(b.max_f32(), 931.1488);
        let v = b.values();
        assert_eq!(v.len(), 192);
        assert_eq!(v[1], 427.65);
        assert_eq!(*v.last().unwrap(), 931.1488);
    }

    #[test]
    fn base_range_three_fields() {
        let r = DepthRange { min: 400.0, interval: 2.5, max: Some(400.0 + 2.5 * 200.0), num: Some(200) };
        let b = BaseRange::from(&r, 100, 1.0).unwrap();
        assert!((b.interval - 5.0).abs() < 1e-12);
        assert!((b.depth_max - (400.0 + 99.0 * 5.0)).abs() < 1e-3);
        assert!(BaseRange::from(&r, 0, 1.0).is_err());
        assert!(BaseRange::from(&r, 10, -1.0).is_err());
    }

    #[test]
    fn stage1_is_inclusive() {
        let b = dtu();
        let h = stage1_hypotheses(&b, 48, 2, 3);
        assert_eq!(h.dim(), (48, 2, 3));
        assert_eq!(h[[0, 1, 2]], 425.0);
        assert_eq!(h[[47, 0, 0]], 931.1488);
    }

    #[test]
    fn refined_constant_depth() {
        let b = dtu();
        let prev = Array2::from_elem((4, 5), 600.0f32);
        let h = refined_hypotheses(&b, prev.view(), 8, 0.75, 16, 20, 16, 20).unwrap();
        let iv = b.hypothesis_interval() * 0.75;
        assert!((h[[0, 3, 3]] - (600.0 - 3.0 * iv)).abs() < 1e-3);
        assert!((h[[7, 3, 3]] - (600.0 + 4.0 * iv)).abs() < 1e-3);
        // Clamped at the ends of the range.
        let prev = Array2::from_elem((4, 5), 426.0f32);
        let h = stage_hypotheses(&b, 2, Some(prev.view()), 32, 1.5, 64, 80).unwrap();
        assert_eq!(h.dim(), (32, 16, 20));
        assert_eq!(h[[0, 0, 0]], 425.0);
        assert!(stage_hypotheses(&b, 2, None, 32, 1.5, 64, 80).is_err());
    }

    #[test]
    fn torch_resize_matches_known_values() {
        // torch.nn.functional.interpolate([[1, 2], [3, 4]], size=(4, 4), mode="bilinear")
        let a = ndarray::array![[1.0f32, 2.0], [3.0, 4.0]];
        let r = resize_bilinear_align_false(a.view(), 4, 4);
        let want = [1.0, 1.25, 1.75, 2.0, 1.5, 1.75, 2.25, 2.5];
        assert_eq!(r.as_slice().unwrap()[..8], want);
        // A 2x downscale averages 2x2 blocks.
        let b = Array2::from_shape_fn((4, 4), |(y, x)| (y * 4 + x) as f32);
        let d = resize_bilinear_align_false(b.view(), 2, 2);
        assert_eq!(d[[0, 0]], 2.5);
        assert_eq!(d[[1, 1]], 12.5);
    }
}
