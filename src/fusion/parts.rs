//! One cloud in parts: part `K` of `N` fuses the points whose reference back-projection lies in
//! slab `K` of space, and the `N` parts together are, point for point, the cloud of one streamed
//! Gipuma fusion with the same neighbour lists.
//!
//! # Why this is exact
//!
//! A point is made while its reference view `r` is processed, from a *candidate*: a pixel `p` of
//! `r` with a depth, back-projected to `X`. Whether the candidate is kept, and the point it gives,
//! depend only on the depth maps (of `r` and the views of its list). Its used-mark alone depends
//! on the passes of the views before `r`: it is set when an earlier kept candidate, itself not
//! used, agreed with `p`. Ownership is by `X[axis]` in slab `[c_K, c_K+1)` (cuts from the views'
//! footprints), a value every process computes bit for bit alike.
//!
//! A part fuses every candidate with `X[axis]` in its slab widened by a margin, `[lo, hi]`, over
//! every view that can have one (a view's footprint, the exact extent of its back-projections,
//! meets `[lo, hi]`), in view order, and tracks which used-marks it cannot decide: a candidate is
//! *unsure* when a point that could mark it (within [`super::gipuma::PartPass::reach`], a bound
//! from the disparity test) might lie outside `[lo, hi]`, or when an unsure kept candidate marked
//! it. Unsure kept candidates set unsure marks; a sure mark always wins (the pixel is used). So
//! every sure candidate's mark is the one of the whole run, by induction over the views, and a part
//! whose owned kept candidates are all sure outputs exactly the whole run's points of its slab, in
//! the whole run's order. A part that meets an unsure owned kept candidate starts again with twice
//! the margin; once `[lo, hi]` holds every footprint nothing can be unsure, so it ends.
//!
//! The merged parts are therefore the cloud of one fuse, bit for bit and in order (the origins give
//! the order: reference view, then the tile and pixel order of the fusion kernel).

use super::geometry::ViewGeometry;
use super::options::GipumaOptions;
use super::streaming::{fuse_part_streaming, PartScope, PointsOut, StreamStats, ViewSource};
use super::FusionSummary;
use crate::error::{Error, Result};
use crate::geometry::camera::Camera;
use serde::{Deserialize, Serialize};

/// Quantiles kept per axis in a [`Footprint`].
pub const FOOTPRINT_QUANTILES: usize = 17;

/// Where a view's candidates lie: the exact bounds of the back-projections of its pixels with a
/// depth (`> 0`, finite; filters only remove such pixels), and quantiles of a sample of them
/// per axis (to balance the parts).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Footprint {
    pub min: [f64; 3],
    pub max: [f64; 3],
    pub quantiles: [Vec<f64>; 3],
    /// Pixels with a depth.
    pub pixels: usize,
}

/// The footprint of one depth map (`None` when no pixel has a depth, or the camera cannot
/// back-project: such a view makes no point).
pub fn footprint(camera: &Camera, depth: &ndarray::Array2<f32>) -> Option<Footprint> {
    let geom = ViewGeometry::new(camera)?;
    let (h, w) = depth.dim();
    let mut min = [f64::INFINITY; 3];
    let mut max = [f64::NEG_INFINITY; 3];
    let mut samples: [Vec<f64>; 3] = Default::default();
    let mut pixels = 0usize;
    for y in 0..h {
        for x in 0..w {
            let d = depth[[y, x]];
            if !(d > 0.0 && d.is_finite()) {
                continue;
            }
            let p = geom.back_project(x as f64, y as f64, d as f64);
            for a in 0..3 {
                min[a] = min[a].min(p[a]);
                max[a] = max[a].max(p[a]);
            }
            if pixels.is_multiple_of(13) {
                for a in 0..3 {
                    samples[a].push(p[a]);
                }
            }
            pixels += 1;
        }
    }
    if pixels == 0 || min.iter().chain(&max).any(|v| !v.is_finite()) {
        return None;
    }
    let quantiles = samples.map(|mut s| {
        s.sort_by(f64::total_cmp);
        (0..FOOTPRINT_QUANTILES).map(|q| s[q * (s.len() - 1) / (FOOTPRINT_QUANTILES - 1)]).collect()
    });
    Some(Footprint { min, max, quantiles, pixels })
}

/// How space is cut into parts: slabs along `axis` at `cuts` (`count - 1` increasing values).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PartPlan {
    pub count: usize,
    pub axis: usize,
    pub cuts: Vec<f64>,
    /// The extent of the candidates along `axis` (footprint bounds).
    pub lo: f64,
    pub hi: f64,
    /// The margin a part starts with (then doubled until the part is exact).
    pub margin: f64,
}

/// At most this many parts (`--part K/N`, `--merge N`): each part is one `fuse` run, and a plan
/// holds a cut per part (`--part 0/99999999999` asked for 745 GiB of cuts, an abort).
pub const MAX_PARTS: usize = 1 << 16;

impl PartPlan {
    /// Cuts balancing the candidates: at the quantiles `1/N, 2/N, ..` of all views' quantiles
    /// weighted by their pixel counts, along the axis where the parts read the fewest views. The
    /// margin starts at 2 % of the central 90 % of the candidates' spread along it.
    pub fn new(footprints: &[Option<Footprint>], count: usize) -> Result<Self> {
        if count == 0 {
            return Err(Error::InvalidOption {
                name: "--part",
                value: "K/0".into(),
                msg: "N must be at least 1".into(),
            });
        }
        if count > MAX_PARTS {
            return Err(Error::InvalidOption {
                name: "--part",
                value: format!("K/{count}"),
                msg: format!("N must be at most {MAX_PARTS} (each part is one fuse run)"),
            });
        }
        let fps: Vec<&Footprint> = footprints.iter().flatten().collect();
        if fps.is_empty() {
            return Err(Error::Fusion("no view has a depth: there is nothing to fuse in parts".into()));
        }
        let weighted = |a: usize| -> Vec<(f64, f64)> {
            let mut v: Vec<(f64, f64)> =
                fps.iter().flat_map(|f| f.quantiles[a].iter().map(move |&q| (q, f.pixels as f64))).collect();
            v.sort_by(|x, y| x.0.total_cmp(&y.0));
            v
        };
        let quantile = |v: &[(f64, f64)], t: f64| -> f64 {
            let total: f64 = v.iter().map(|e| e.1).sum();
            let mut acc = 0.0;
            for e in v {
                acc += e.1;
                if acc >= t * total {
                    return e.0;
                }
            }
            v.last().map_or(0.0, |e| e.0)
        };
        let along = |axis: usize| {
            let v = weighted(axis);
            let spread = quantile(&v, 0.95) - quantile(&v, 0.05);
            let cuts: Vec<f64> = (1..count).map(|k| quantile(&v, k as f64 / count as f64)).collect();
            let lo = fps.iter().map(|f| f.min[axis]).fold(f64::INFINITY, f64::min);
            let hi = fps.iter().map(|f| f.max[axis]).fold(f64::NEG_INFINITY, f64::max);
            let margin = (0.02 * spread).max(1e-9 * (hi - lo).abs()).max(f64::MIN_POSITIVE);
            Self { count, axis, cuts, lo, hi, margin }
        };
        // The axis along which the views are read by the fewest parts (a view is read by every
        // part whose widened slab its footprint meets); ties: the first axis.
        let reads = |plan: &Self| -> usize {
            (0..count)
                .map(|k| {
                    let (o_lo, o_hi) = plan.owned(k);
                    let (lo, hi) = (o_lo - plan.margin, o_hi + plan.margin);
                    fps.iter().filter(|f| f.max[plan.axis] >= lo && f.min[plan.axis] <= hi).count()
                })
                .sum()
        };
        let plans: Vec<Self> = (0..3).map(along).collect();
        let best = (0..3).min_by_key(|&a| (reads(&plans[a]), a)).unwrap_or(0);
        Ok(plans[best].clone())
    }

    /// The slab part `k` owns: `[own_lo, own_hi)`.
    pub fn owned(&self, k: usize) -> (f64, f64) {
        let lo = if k == 0 { f64::NEG_INFINITY } else { self.cuts[k - 1] };
        let hi = if k + 1 >= self.count { f64::INFINITY } else { self.cuts[k] };
        (lo, hi)
    }
}

/// `K/N` of `--part` (K from 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PartIndex {
    pub index: usize,
    pub count: usize,
}

impl std::str::FromStr for PartIndex {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let bad =
            |msg: &str| Error::InvalidOption { name: "--part", value: s.to_string(), msg: msg.to_string() };
        let (k, n) = s.split_once('/').ok_or_else(|| bad("expected K/N, e.g. 0/4 (K from 0)"))?;
        let k: usize = k.trim().parse().map_err(|_| bad("K is not a whole number"))?;
        let n: usize = n.trim().parse().map_err(|_| bad("N is not a whole number"))?;
        if n == 0 {
            return Err(bad("N must be at least 1"));
        }
        if n > MAX_PARTS {
            return Err(bad(&format!("N must be at most {MAX_PARTS} (each part is one fuse run)")));
        }
        if k >= n {
            return Err(bad(&format!("K must be below N: parts are numbered 0 to {}", n - 1)));
        }
        Ok(Self { index: k, count: n })
    }
}

/// What [`fuse_part`] hands its sink.
pub enum PartEvent<'a> {
    /// Points of the part with their tracks, in the whole run's order.
    Points(PointsOut<'a>),
    /// The margin was too narrow: forget every point so far, the part starts again.
    Restart { margin: f64 },
}

/// What a part did.
#[derive(Debug, Clone)]
pub struct PartReport {
    /// The margin of the attempt that was exact.
    pub margin: f64,
    /// Attempts (1 when the first margin sufficed).
    pub attempts: usize,
    pub summary: FusionSummary,
    pub stats: StreamStats,
    /// Views read as reference views (the others can hold no candidate of the part).
    pub reference_views: usize,
}

/// Part `part.index` of `plan`: the points of one [`super::streaming::fuse_gipuma_streaming`]
/// run over `source` with lists `others` whose reference back-projection lies in the part's slab.
/// `cameras` and `footprints` are those of the views of `source`.
#[allow(clippy::too_many_arguments)]
pub fn fuse_part(
    source: &dyn ViewSource,
    cameras: &[Camera],
    footprints: &[Option<Footprint>],
    others: &[Vec<usize>],
    opts: &GipumaOptions,
    max_memory: usize,
    plan: &PartPlan,
    part: PartIndex,
    mut sink: impl FnMut(PartEvent<'_>) -> Result<()>,
) -> Result<PartReport> {
    let n = source.len();
    if cameras.len() != n || footprints.len() != n || others.len() != n {
        return Err(Error::Fusion(format!(
            "{n} views, but {} cameras, {} footprints and {} neighbour lists",
            cameras.len(),
            footprints.len(),
            others.len()
        )));
    }
    if part.count != plan.count || part.index >= plan.count {
        return Err(Error::Fusion(format!(
            "part {}/{} of a plan of {} parts",
            part.index, part.count, plan.count
        )));
    }
    let fb_min = smallest_fb(cameras, others);
    let (own_lo, own_hi) = plan.owned(part.index);
    let mut margin = plan.margin;
    for attempt in 1.. {
        let (mut lo, mut hi) = (own_lo - margin, own_hi + margin);
        if lo <= plan.lo && hi >= plan.hi {
            (lo, hi) = (f64::NEG_INFINITY, f64::INFINITY);
        }
        let refs: Vec<bool> = footprints
            .iter()
            .map(|f| f.as_ref().is_some_and(|f| f.max[plan.axis] >= lo && f.min[plan.axis] <= hi))
            .collect();
        let scope = PartScope { axis: plan.axis, lo, hi, own_lo, own_hi, refs, fb_min: fb_min.clone() };
        let (summary, stats) =
            fuse_part_streaming(source, others, opts, max_memory, &scope, |p| sink(PartEvent::Points(p)))?;
        if stats.unresolved == 0 {
            let reference_views = stats.reference_views;
            return Ok(PartReport { margin, attempts: attempt, summary, stats, reference_views });
        }
        if lo == f64::NEG_INFINITY && hi == f64::INFINITY {
            // Nothing can be unsure when every candidate is fused; reaching here is a bug.
            return Err(Error::Fusion("a part over the whole scene left points undecided".into()));
        }
        tracing::info!(
            part = part.index,
            margin,
            unresolved = stats.unresolved,
            "part: margin too narrow for an exact part; doubling it"
        );
        margin *= 2.0;
        sink(PartEvent::Restart { margin })?;
    }
    unreachable!("the attempts loop only ends by returning")
}

/// Per view `r`: the smallest `f_s * |C_s - C_r|` over the views `s < r` whose lists hold `r`
/// (those whose points can mark `r`'s pixels); infinite when there is none.
fn smallest_fb(cameras: &[Camera], others: &[Vec<usize>]) -> Vec<f64> {
    let n = cameras.len();
    let centres: Vec<_> = cameras.iter().map(|c| c.center()).collect();
    let mut fb = vec![f64::INFINITY; n];
    for (s, list) in others.iter().enumerate() {
        let f = cameras[s].k[(0, 0)];
        for &r in list {
            if r > s && r < n {
                let v = f * (centres[s] - centres[r]).norm();
                // A focal length or baseline that is not a number bounds nothing.
                fb[r] = if v.is_nan() { 0.0 } else { fb[r].min(v) };
            }
        }
    }
    fb
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn part_index_parses_and_refuses() {
        assert_eq!("1/4".parse::<PartIndex>().unwrap(), PartIndex { index: 1, count: 4 });
        for bad in ["4/4", "1/0", "x/2", "3"] {
            let e = bad.parse::<PartIndex>().unwrap_err().to_string();
            assert!(e.contains("--part"), "{e}");
        }
    }
}
