//! View selection and depth ranges for scenes that come without them (COLMAP, Middlebury).
//!
//! * [`pairs_from_points`]: the MVSNet score. Sources of view `i` are ranked by
//!   `s(i, j) = sum over sparse points p seen by both of G(theta_ij(p))`, where `theta_ij(p)` is the
//!   triangulation angle at `p` between the two camera centres and `G` is a piecewise Gaussian
//!   peaked at `theta0` (5 degrees): `exp(-(theta - theta0)^2 / (2 sigma^2))` with `sigma = 1` degree
//!   below `theta0` and 10 degrees above.
//! * [`pairs_from_cameras`]: the same Gaussian of the angle at the scene centre when there are no
//!   points, times the agreement of the optical axes and the ratio of the two distances to the
//!   centre (a source much nearer or farther sees the centre at another scale).
//! * [`range_from_depths`]: a robust depth range from the depths of the sparse points of a view.
//! * [`frustum_depth_ranges`]: a depth range from where the view frustums overlap.

use std::collections::HashMap;

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use super::{SceneOptions, View};
use crate::geometry::camera::DepthRange;

/// Parameters of the angle score `G` (degrees).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SelectionParams {
    /// Best triangulation angle.
    pub theta0_deg: f64,
    /// Spread below `theta0`.
    pub sigma1_deg: f64,
    /// Spread above `theta0`.
    pub sigma2_deg: f64,
}

impl Default for SelectionParams {
    /// MVSNet's values: 5, 1 and 10 degrees.
    fn default() -> Self {
        Self { theta0_deg: 5.0, sigma1_deg: 1.0, sigma2_deg: 10.0 }
    }
}

impl SelectionParams {
    /// `G(theta)` for an angle in degrees.
    pub fn angle_score(&self, theta_deg: f64) -> f64 {
        let sigma = if theta_deg <= self.theta0_deg { self.sigma1_deg } else { self.sigma2_deg };
        (-(theta_deg - self.theta0_deg).powi(2) / (2.0 * sigma * sigma)).exp()
    }
}

/// Angle in degrees at `x` between the rays to `a` and `b` (`None` when `x` coincides with one).
pub fn triangulation_angle(x: &Vector3<f64>, a: &Vector3<f64>, b: &Vector3<f64>) -> Option<f64> {
    let (ra, rb) = (a - x, b - x);
    let (na, nb) = (ra.norm(), rb.norm());
    if na <= 0.0 || nb <= 0.0 || !(na.is_finite() && nb.is_finite()) {
        return None;
    }
    Some((ra.dot(&rb) / (na * nb)).clamp(-1.0, 1.0).acos().to_degrees())
}

fn rank(scores: impl IntoIterator<Item = (usize, f64)>, max_sources: usize) -> Vec<(usize, f32)> {
    let mut v: Vec<(usize, f32)> =
        scores.into_iter().filter(|(_, s)| s.is_finite() && *s > 0.0).map(|(j, s)| (j, s as f32)).collect();
    v.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    v.truncate(max_sources);
    v
}

/// MVSNet view selection from sparse points: `centres[i]` is the centre of view `i`, each point is
/// its position and the views that see it. Returns per view at most `max_sources` `(view, score)`,
/// best first; views sharing no point with view `i` are not listed.
pub fn pairs_from_points(
    centres: &[Vector3<f64>],
    points: &[(Vector3<f64>, Vec<usize>)],
    params: &SelectionParams,
    max_sources: usize,
) -> Vec<Vec<(usize, f32)>> {
    let n = centres.len();
    let mut acc: Vec<HashMap<usize, f64>> = vec![HashMap::new(); n];
    for (x, track) in points {
        for (a, &i) in track.iter().enumerate() {
            for &j in &track[a + 1..] {
                if i == j || i >= n || j >= n {
                    continue;
                }
                let Some(theta) = triangulation_angle(x, &centres[i], &centres[j]) else {
                    continue;
                };
                let s = params.angle_score(theta);
                *acc[i].entry(j).or_insert(0.0) += s;
                *acc[j].entry(i).or_insert(0.0) += s;
            }
        }
    }
    acc.into_iter().map(|m| rank(m, max_sources)).collect()
}

fn optical_axis(v: &View) -> Vector3<f64> {
    v.camera.rotation().row(2).transpose().normalize()
}

/// The least-squares point nearest to all optical axes (where the cameras look), if well defined.
pub fn axes_focus(views: &[View]) -> Option<Vector3<f64>> {
    let mut a = Matrix3::zeros();
    let mut b = Vector3::zeros();
    for v in views {
        let (c, d) = (v.camera.center(), optical_axis(v));
        let p = Matrix3::identity() - d * d.transpose();
        a += p;
        b += p * c;
    }
    let x = a.try_inverse()? * b;
    x.iter().all(|v| v.is_finite()).then_some(x)
}

fn range_max(r: &DepthRange) -> f64 {
    r.max
        .unwrap_or(r.min + f64::from(r.num.unwrap_or(crate::engine::cascade::DEFAULT_NUM_DEPTH)) * r.interval)
}

/// View selection from the cameras alone. Each view `i` looks at a point `X_i`: `centre` when
/// given (e.g. a bounding box centre), else the point of its optical axis nearest to where all axes
/// meet (when that lies in front and inside the view's depth range, if it has one), else the point
/// of its axis at the geometric mean of its depth range, else at the mean camera spacing. A source `j` scores
/// `G(angle at X_i) * (1 + a_i . a_j) / 2 * min(d_i, d_j) / max(d_i, d_j)` (axes `a`, distances `d`
/// to `X_i`) when `X_i` lies in front of both and inside `j`'s image; others are not listed.
pub fn pairs_from_cameras(
    views: &[View],
    centre: Option<Vector3<f64>>,
    params: &SelectionParams,
    max_sources: usize,
) -> Vec<Vec<(usize, f32)>> {
    let focus = if centre.is_none() { axes_focus(views) } else { None };
    let centres: Vec<Vector3<f64>> = views.iter().map(|v| v.camera.center()).collect();
    let axes: Vec<Vector3<f64>> = views.iter().map(optical_axis).collect();
    let spread = {
        let n = (centres.len().max(2) - 1) as f64;
        centres.iter().map(|c| (c - centres[0]).norm()).sum::<f64>() / n
    };
    views
        .iter()
        .enumerate()
        .map(|(i, vi)| {
            let ci = centres[i];
            let x = match centre {
                Some(c) => c,
                None => {
                    let range = vi.depth.map(|r| (r.min, range_max(&r)));
                    let d = focus
                        .map(|f| (f - ci).dot(&axes[i]))
                        .filter(|&d| d > 0.0 && range.is_none_or(|(lo, hi)| lo <= d && d <= hi))
                        .or_else(|| range.map(|(lo, hi)| (lo.max(f64::MIN_POSITIVE) * hi).sqrt()))
                        .unwrap_or(spread.max(f64::MIN_POSITIVE));
                    ci + axes[i] * d
                }
            };
            let (_, _, zi) = vi.camera.project(&x);
            if zi.is_nan() || zi <= 0.0 {
                return Vec::new();
            }
            let di = (ci - x).norm();
            let scores = views.iter().enumerate().filter(|&(j, _)| j != i).filter_map(|(j, vj)| {
                let cj = centres[j];
                if (cj - ci).norm() <= 1e-12 * di {
                    return None;
                }
                let (u, v, z) = vj.camera.project(&x);
                let inside =
                    z > 0.0 && u >= 0.0 && v >= 0.0 && u < f64::from(vj.width) && v < f64::from(vj.height);
                if !inside {
                    return None;
                }
                let theta = triangulation_angle(&x, &ci, &cj)?;
                let dj = (cj - x).norm();
                let s = params.angle_score(theta)
                    * 0.5
                    * (1.0 + axes[i].dot(&axes[j]))
                    * (di.min(dj) / di.max(dj));
                Some((j, s))
            });
            rank(scores.collect::<Vec<_>>(), max_sources)
        })
        .collect()
}

/// A depth range spanning `[near, far]` in `numdepth` intervals.
pub fn range_between(near: f64, far: f64, numdepth: u32) -> DepthRange {
    let n = numdepth.max(1);
    DepthRange { min: near, interval: (far - near) / f64::from(n), max: Some(far), num: Some(n) }
}

/// The depth range of a view from the depths of the sparse points it sees: the
/// `opts.depth_percentile`-th and `(100 - p)`-th percentiles (nearest rank), times `1 - margin` and
/// `1 + margin`. `None` without a positive finite depth.
pub fn range_from_depths(mut depths: Vec<f64>, opts: &SceneOptions) -> Option<DepthRange> {
    depths.retain(|d| d.is_finite() && *d > 0.0);
    if depths.is_empty() {
        return None;
    }
    depths.sort_by(f64::total_cmp);
    let n = depths.len();
    let p = (opts.depth_percentile / 100.0).clamp(0.0, 0.5);
    let lo = depths[((n - 1) as f64 * p).floor() as usize];
    let hi = depths[((n - 1) as f64 * (1.0 - p)).ceil() as usize];
    let near = lo * (1.0 - opts.depth_margin);
    let mut far = hi * (1.0 + opts.depth_margin);
    if far <= near {
        far = near * 1.01 + f64::MIN_POSITIVE;
    }
    Some(range_between(near, far, opts.numdepth))
}

/// The smallest triangulation angle a guessed depth range extends to ([`frustum_depth_ranges`]).
pub const MIN_TRIANGULATION_DEG: f64 = 2.0;

/// Depth ranges from the overlap of the view frustums. Along the rays of a 7x7 grid of pixels of
/// view `i`, depths are sampled log-spaced over six decades around the camera spacing; each sample
/// counts the other views that see it (in front, inside the image; with more than 48 views, the 48
/// with the nearest centres). The range spans the samples seen by at least half of the best count,
/// one sample wider on each side, and no farther than where the baseline to the nearest other camera
/// subtends [`MIN_TRIANGULATION_DEG`]. `None` for a view whose rays no other view sees.
pub fn frustum_depth_ranges(views: &[View], numdepth: u32) -> Vec<Option<DepthRange>> {
    const GRID: usize = 7;
    const SAMPLES: usize = 181;
    const MAX_OTHERS: usize = 48;
    let centres: Vec<Vector3<f64>> = views.iter().map(|v| v.camera.center()).collect();
    let mut dists: Vec<f64> = Vec::new();
    for (a, ca) in centres.iter().enumerate() {
        for cb in &centres[a + 1..] {
            let d = (ca - cb).norm();
            if d.is_finite() && d > 0.0 {
                dists.push(d);
            }
        }
    }
    dists.sort_by(f64::total_cmp);
    let scale = dists.get(dists.len() / 2).copied().unwrap_or(1.0);
    let (lo, hi) = (scale * 1e-3, scale * 1e3);
    let step = (hi / lo).powf(1.0 / (SAMPLES - 1) as f64);
    let depths: Vec<f64> = (0..SAMPLES).map(|k| lo * step.powi(k as i32)).collect();
    // 3x4 projections K [R t].
    let proj: Vec<nalgebra::Matrix3x4<f64>> =
        views.iter().map(|v| v.camera.k * v.camera.extrinsic.fixed_view::<3, 4>(0, 0)).collect();

    views
        .par_iter()
        .enumerate()
        .map(|(i, vi)| {
            let mut others: Vec<usize> = (0..views.len()).filter(|&j| j != i).collect();
            if others.len() > MAX_OTHERS {
                others.sort_by(|&a, &b| {
                    (centres[a] - centres[i]).norm().total_cmp(&(centres[b] - centres[i]).norm())
                });
                others.truncate(MAX_OTHERS);
            }
            let kinv = vi.camera.k.try_inverse()?;
            let rt = vi.camera.rotation().transpose();
            let mut counts = vec![0usize; SAMPLES];
            for gy in 0..GRID {
                for gx in 0..GRID {
                    let px = (gx as f64 + 0.5) / GRID as f64 * f64::from(vi.width);
                    let py = (gy as f64 + 0.5) / GRID as f64 * f64::from(vi.height);
                    // World point at depth d: centre + d * dir.
                    let dir = rt * (kinv * Vector3::new(px, py, 1.0));
                    for (k, &d) in depths.iter().enumerate() {
                        let x = centres[i] + dir * d;
                        let xh = nalgebra::Vector4::new(x.x, x.y, x.z, 1.0);
                        let seen = others
                            .iter()
                            .filter(|&&j| {
                                let p = proj[j] * xh;
                                let z = p.z;
                                let (w, h) = (f64::from(views[j].width), f64::from(views[j].height));
                                z > 0.0 && p.x >= 0.0 && p.y >= 0.0 && p.x < w * z && p.y < h * z
                            })
                            .count();
                        counts[k] = counts[k].max(seen);
                    }
                }
            }
            let best = counts.iter().copied().max().unwrap_or(0);
            if best == 0 {
                return None;
            }
            let need = best.div_ceil(2).max(1);
            let first = counts.iter().position(|&c| c >= need)?;
            let last = counts.iter().rposition(|&c| c >= need)?;
            let near = depths[first] / step;
            let mut far = depths[last] * step;
            // Nearly parallel views overlap out to the end of the samples, far beyond any depth they
            // can triangulate: bound the far end where the nearest other camera's baseline subtends
            // MIN_TRIANGULATION_DEG.
            let baseline =
                others.iter().map(|&j| (centres[j] - centres[i]).norm()).fold(f64::INFINITY, f64::min);
            if baseline.is_finite() && baseline > 0.0 {
                let bound = baseline / MIN_TRIANGULATION_DEG.to_radians().tan();
                if far > bound && bound > near * step {
                    far = bound;
                }
            }
            Some(range_between(near, far, numdepth))
        })
        .collect()
}
