//! Depth maps to one point cloud.
//!
//! Two methods, both parallel with rayon and deterministic (the same input gives the same cloud,
//! bit for bit, whatever the number of threads):
//!
//! - [`fuse_gipuma`]: Gipuma-style fusion with fusibile's semantics (spec section 7): disparity-space
//!   depth check, optional normal check, averaging, `num_consistent`, used-pixel marking across
//!   views, reference views in order. See [`gipuma`] for the exact rules and the determinism argument.
//! - [`fuse_consistency`]: MVSNet / Vis-MVSNet geometric-consistency fusion. See [`consistency`].
//!
//! The problem is a slice of [`FusionView`]s (one per view, each at its depth-map resolution) plus
//! optional source lists; the result is a [`FusedCloud`] with a [`FusionSummary`]. Views without
//! normal maps get normals estimated from their (filtered) depth ([`crate::geometry::normals`]).

use std::borrow::Cow;
use std::fmt;
use std::time::Duration;

use ndarray::{Array2, Array3};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::geometry::camera::Camera;

pub mod consistency;
pub(crate) mod geometry;
pub mod gipuma;
pub mod options;
pub mod parts;
pub mod streaming;
pub mod synthetic;

pub use consistency::fuse_consistency;
pub use gipuma::fuse_gipuma;
pub use options::{parse_prob_thresholds, ConsistencyOptions, FusionMethod, GipumaOptions};

use geometry::ViewGeometry;

/// One view's input to fusion, everything at the depth-map resolution `[H, W]`.
#[derive(Debug, Clone)]
pub struct FusionView {
    /// Camera at the depth-map resolution.
    pub camera: Camera,
    /// Depth (z in the camera frame) `[H, W]`; `<= 0` or not finite means no depth.
    pub depth: Array2<f32>,
    /// Per-stage confidence maps, each resized to `[H, W]` by the caller; may be empty (no filter).
    pub confidence: Vec<Array2<f32>>,
    /// Colours `[H, W, 3]`, RGB.
    pub colors: Array3<u8>,
    /// World-frame unit normals `[H, W, 3]`; `None`: estimated from the depth map.
    pub normals: Option<Array3<f32>>,
    /// Name of the view (used in messages and by the COLMAP workspace writer).
    pub name: String,
}

/// Where a fused point came from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
pub struct PointOrigin {
    /// Index of the reference view.
    pub view: u32,
    /// Reference pixel.
    pub x: u32,
    pub y: u32,
    /// Number of other views that agreed (the reference itself not counted).
    pub num_consistent: u32,
}

/// One observation of a fused point: a view and the pixel of its depth map that confirmed the point.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
pub struct TrackElement {
    /// Index of the view in the fusion input.
    pub view: u32,
    pub x: u32,
    pub y: u32,
}

/// For every fused point, the views and pixels that made it: the reference pixel first, then the
/// agreeing pixels of the other views in the order they were checked (the pixels averaged into
/// the point). Stored flat: point `i` owns `elements[offsets[i]..offsets[i + 1]]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Tracks {
    pub offsets: Vec<usize>,
    pub elements: Vec<TrackElement>,
}

impl Default for Tracks {
    fn default() -> Self {
        Self { offsets: vec![0], elements: Vec::new() }
    }
}

impl Tracks {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.offsets.len() - 1
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The track of point `i`.
    pub fn get(&self, i: usize) -> &[TrackElement] {
        &self.elements[self.offsets[i]..self.offsets[i + 1]]
    }

    pub(crate) fn extend(&mut self, lens: &[u32], elements: &[TrackElement]) {
        let mut end = *self.offsets.last().unwrap_or(&0);
        for &n in lens {
            end += n as usize;
            self.offsets.push(end);
        }
        self.elements.extend_from_slice(elements);
    }
}

/// Per-view statistics of one fusion run.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewSummary {
    pub name: String,
    /// Pixels with a depth after the probability filter.
    pub valid_pixels: usize,
    /// Valid pixels skipped as reference because an earlier reference view had used them (Gipuma).
    pub skipped_used: usize,
    /// Points kept with this view as the reference.
    pub kept: usize,
}

impl ViewSummary {
    /// `kept / valid_pixels` (0 for a view without valid pixels).
    pub fn kept_fraction(&self) -> f32 {
        if self.valid_pixels == 0 {
            0.0
        } else {
            (self.kept as f64 / self.valid_pixels as f64) as f32
        }
    }
}

/// What a fusion run did.
#[derive(Debug, Clone, PartialEq)]
pub struct FusionSummary {
    /// `gipuma` or `consistency`.
    pub method: &'static str,
    pub num_points: usize,
    pub views: Vec<ViewSummary>,
    /// Wall time of the fusion call.
    pub elapsed: Duration,
}

impl fmt::Display for FusionSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{} fusion: {} points from {} views in {:.3} s",
            self.method,
            self.num_points,
            self.views.len(),
            self.elapsed.as_secs_f64()
        )?;
        for (i, v) in self.views.iter().enumerate() {
            writeln!(
                f,
                "  view {i:>4} {:<24} valid {:>9}  used-skipped {:>9}  kept {:>9} ({:5.1} %)",
                v.name,
                v.valid_pixels,
                v.skipped_used,
                v.kept,
                100.0 * v.kept_fraction()
            )?;
        }
        Ok(())
    }
}

/// The fused point cloud. `points`, `normals`, `colors` and `origins` have one entry per point.
#[derive(Debug, Clone, PartialEq)]
pub struct FusedCloud {
    pub points: Vec<[f32; 3]>,
    /// Unit normals (the zero vector where none could be estimated).
    pub normals: Vec<[f32; 3]>,
    pub colors: Vec<[u8; 3]>,
    pub origins: Vec<PointOrigin>,
    /// Which views and pixels confirmed each point; only when asked for ([`fuse_with_tracks`]).
    pub tracks: Option<Tracks>,
    /// Per view: [`ViewSummary::kept_fraction`].
    pub per_view_kept: Vec<f32>,
    pub summary: FusionSummary,
}

impl FusedCloud {
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    pub(crate) fn empty(method: &'static str) -> Self {
        Self {
            points: Vec::new(),
            normals: Vec::new(),
            colors: Vec::new(),
            origins: Vec::new(),
            tracks: None,
            per_view_kept: Vec::new(),
            summary: FusionSummary { method, num_points: 0, views: Vec::new(), elapsed: Duration::ZERO },
        }
    }

    /// Adds `part`; [`Error::OutOfMemory`] when the system refuses the room for it.
    pub(crate) fn append(&mut self, part: PointBatch) -> Result<()> {
        let n = part.points.len();
        let total = self.points.len() + n;
        let room = |bytes: usize| {
            Error::OutOfMemory(format!(
                "the fused cloud of {total} points needs {} MiB more (fuse fewer views or depth maps of a \
                 smaller --max-size, or fuse with `cdsmvs-run fuse`, which streams the points to the file)",
                bytes.div_ceil(1 << 20)
            ))
        };
        self.points.try_reserve(n).map_err(|_| room(n * 12))?;
        self.normals.try_reserve(part.normals.len()).map_err(|_| room(n * 12))?;
        self.colors.try_reserve(part.colors.len()).map_err(|_| room(n * 3))?;
        self.origins
            .try_reserve(part.origins.len())
            .map_err(|_| room(n * std::mem::size_of::<PointOrigin>()))?;
        self.points.extend(part.points);
        self.normals.extend(part.normals);
        self.colors.extend(part.colors);
        self.origins.extend(part.origins);
        if let Some(t) = self.tracks.as_mut() {
            t.extend(&part.track_lens, &part.track_elements);
        }
        Ok(())
    }

    pub(crate) fn finish(&mut self, views: Vec<ViewSummary>, elapsed: Duration) {
        self.per_view_kept = views.iter().map(ViewSummary::kept_fraction).collect();
        self.summary.num_points = self.points.len();
        self.summary.views = views;
        self.summary.elapsed = elapsed;
    }
}

/// Width and height of the tiles a reference view is cut into for parallel work.
pub const TILE_W: usize = 16;
pub const TILE_H: usize = 16;
/// Pixels of a tile.
pub const TILE: usize = TILE_W * TILE_H;

/// A rectangle `[x0, x1) x [y0, y1)` of a reference view.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Tile {
    pub x0: usize,
    pub y0: usize,
    pub x1: usize,
    pub y1: usize,
}

/// The tiles of a `width x height` view in raster order.
pub(crate) fn tiles(width: usize, height: usize) -> Vec<Tile> {
    let (tw, th) = (TILE_W, TILE_H);
    let mut out = Vec::with_capacity(width.div_ceil(tw) * height.div_ceil(th));
    for y0 in (0..height).step_by(th) {
        for x0 in (0..width).step_by(tw) {
            out.push(Tile { x0, y0, x1: (x0 + tw).min(width), y1: (y0 + th).min(height) });
        }
    }
    out
}

/// Points produced by one piece of work (a tile of a reference view), in pixel order.
#[derive(Debug, Default)]
pub(crate) struct PointBatch {
    pub points: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    pub colors: Vec<[u8; 3]>,
    pub origins: Vec<PointOrigin>,
    /// Track length of each point and the elements, when tracks are recorded (else empty).
    pub track_lens: Vec<u32>,
    pub track_elements: Vec<TrackElement>,
    pub valid: usize,
    pub skipped_used: usize,
    /// A part only: owned kept candidates whose used-mark the part could not decide.
    pub unresolved: usize,
}

impl PointBatch {
    /// Push the mean of the accumulated pixels, with the given normal.
    #[inline]
    pub fn push_mean(&mut self, sums: &Sums, normal: [f32; 3], origin: PointOrigin) {
        let n = sums.pixels as f64;
        self.points.push([(sums.pos[0] / n) as f32, (sums.pos[1] / n) as f32, (sums.pos[2] / n) as f32]);
        self.normals.push(normal);
        let half = sums.pixels / 2;
        let c = |v: u32| ((v + half) / sums.pixels).min(255) as u8;
        self.colors.push([c(sums.color[0]), c(sums.color[1]), c(sums.color[2])]);
        self.origins.push(origin);
    }
}

/// Running sums of the pixels that make one fused point: position, colour, pixel count (the
/// reference pixel included).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Sums {
    pub pos: [f64; 3],
    pub color: [u32; 3],
    pub pixels: u32,
}

impl Sums {
    #[inline(always)]
    pub fn add(&mut self, p: &[f64; 3], c: [u32; 3]) {
        for k in 0..3 {
            self.pos[k] += p[k];
            self.color[k] += c[k];
        }
        self.pixels += 1;
    }
}

/// A view checked, filtered and flattened for the fusion loops (row-major slices).
pub(crate) struct PreparedView<'a> {
    pub geom: ViewGeometry,
    pub width: usize,
    pub height: usize,
    /// Depth after the probability filter; invalid pixels hold 0.
    pub depth: Cow<'a, [f32]>,
    /// World-frame normals, `3 * width * height`; `None`: estimated pixel by pixel when asked for.
    pub normals: Option<Cow<'a, [f32]>>,
    /// RGB, `3 * width * height`.
    pub colors: Cow<'a, [u8]>,
}

impl PreparedView<'_> {
    /// Normal of pixel `idx` (given, precomputed, or estimated now from the filtered depth; the
    /// same value either way).
    #[inline(always)]
    pub fn normal(&self, idx: usize) -> [f32; 3] {
        match &self.normals {
            Some(n) => {
                let n = &n[idx * 3..idx * 3 + 3];
                [n[0], n[1], n[2]]
            }
            None => crate::geometry::normals::normal_at(
                &self.geom,
                &self.depth,
                self.width,
                self.height,
                idx % self.width,
                idx / self.width,
            ),
        }
    }

    #[inline(always)]
    pub fn color(&self, idx: usize) -> [u8; 3] {
        let c = &self.colors[idx * 3..idx * 3 + 3];
        [c[0], c[1], c[2]]
    }
}

fn view_err(i: usize, v: &FusionView, msg: impl fmt::Display) -> Error {
    Error::Fusion(format!("view {i} ({}): {msg}", v.name))
}

fn contiguous<'a, T: Clone, D: ndarray::Dimension>(a: &'a ndarray::Array<T, D>) -> Cow<'a, [T]> {
    match a.as_slice() {
        Some(s) => Cow::Borrowed(s),
        None => Cow::Owned(a.iter().cloned().collect()),
    }
}

/// Check shapes and cameras, apply the per-stage probability filter and, with
/// `precompute_normals`, estimate the normal maps of views that have none (otherwise their normals
/// are estimated when asked for). Views are prepared in parallel.
///
/// Filter rule: with thresholds `t` and confidence maps `c_s`, a depth is kept when
/// `c_s > t_s` for every stage `s` (strictly; `t` of length 1 applies to every stage; an empty `t`
/// or a view without confidence maps is not filtered). Depths `<= 0` or not finite become 0.
pub(crate) fn prepare_views<'a>(
    views: &'a [FusionView],
    prob_thresholds: &[f32],
    precompute_normals: bool,
) -> Result<Vec<PreparedView<'a>>> {
    check_views_once(views)?;
    if views.is_empty() {
        return Err(Error::Fusion("no views to fuse".into()));
    }
    views
        .par_iter()
        .enumerate()
        .map(|(i, v)| prepare_view(i, v, prob_thresholds, precompute_normals))
        .collect()
}

pub(crate) fn prepare_view<'a>(
    i: usize,
    v: &'a FusionView,
    prob_thresholds: &[f32],
    precompute_normals: bool,
) -> Result<PreparedView<'a>> {
    let (h, w) = v.depth.dim();
    if w == 0 || h == 0 {
        return Err(view_err(i, v, "empty depth map"));
    }
    if w > u32::MAX as usize || h > u32::MAX as usize {
        return Err(view_err(i, v, "depth map too large"));
    }
    if v.colors.dim() != (h, w, 3) {
        return Err(view_err(
            i,
            v,
            format!("colours have shape {:?}, expected [{h}, {w}, 3]", v.colors.shape()),
        ));
    }
    if let Some(n) = &v.normals {
        if n.dim() != (h, w, 3) {
            return Err(view_err(
                i,
                v,
                format!("normals have shape {:?}, expected [{h}, {w}, 3]", n.shape()),
            ));
        }
    }
    for (s, c) in v.confidence.iter().enumerate() {
        if c.dim() != (h, w) {
            return Err(view_err(
                i,
                v,
                format!("confidence map of stage {} has shape {:?}, expected [{h}, {w}]", s + 1, c.shape()),
            ));
        }
    }
    let filter = !v.confidence.is_empty() && !prob_thresholds.is_empty();
    if filter && prob_thresholds.len() != 1 && prob_thresholds.len() != v.confidence.len() {
        return Err(view_err(
            i,
            v,
            format!(
                "{} probability thresholds for {} confidence maps (give one per stage, or a single value)",
                prob_thresholds.len(),
                v.confidence.len()
            ),
        ));
    }
    let geom = ViewGeometry::new(&v.camera)
        .filter(|g| g.fx.is_finite() && g.fx > 0.0)
        .ok_or_else(|| view_err(i, v, "camera intrinsics are singular or not finite (need K[0][0] > 0)"))?;

    let raw = contiguous(&v.depth);
    let is_valid = |d: f32| d > 0.0 && d.is_finite();
    let needs_copy = filter || raw.par_iter().any(|&d| !is_valid(d) && d != 0.0);
    let depth: Cow<'_, [f32]> = if needs_copy {
        let confs: Vec<Cow<'_, [f32]>> =
            if filter { v.confidence.iter().map(contiguous).collect() } else { Vec::new() };
        let mut d = crate::limits::try_with_capacity(raw.len(), || {
            format!("fusing view {i} ({}): a copy of its depth map at {w}x{h}", v.name)
        })?;
        d.extend_from_slice(&raw);
        d.par_iter_mut().enumerate().for_each(|(idx, value)| {
            let mut keep = is_valid(*value);
            if keep && filter {
                for (s, c) in confs.iter().enumerate() {
                    let t = prob_thresholds[if prob_thresholds.len() == 1 { 0 } else { s }];
                    // `!(c > t)` also rejects NaN confidences.
                    let above = c[idx] > t;
                    if !above {
                        keep = false;
                        break;
                    }
                }
            }
            if !keep {
                *value = 0.0;
            }
        });
        Cow::Owned(d)
    } else {
        raw
    };
    let normals = match &v.normals {
        Some(n) => Some(contiguous(n)),
        None if precompute_normals => {
            let normals = crate::geometry::normals::normals_from_slice(&geom, &depth, w, h)
                .map_err(|e| crate::limits::in_context(e, &format!("fusing view {i} ({})", v.name)))?;
            Some(Cow::Owned(normals))
        }
        None => None,
    };
    let colors = contiguous(&v.colors);
    Ok(PreparedView { geom, width: w, height: h, depth, normals, colors })
}

/// The other views checked for each reference view: all other views in index order, or
/// `pairs[r]` (validated: one list per view, indices in range, no self, no duplicates).
pub(crate) fn resolve_others(n: usize, pairs: Option<&[Vec<usize>]>) -> Result<Vec<Vec<usize>>> {
    match pairs {
        None => Ok((0..n).map(|r| (0..n).filter(|&j| j != r).collect()).collect()),
        Some(p) => {
            if p.len() != n {
                return Err(Error::Fusion(format!(
                    "{} source lists for {n} views (need one per view)",
                    p.len()
                )));
            }
            let mut out = Vec::with_capacity(n);
            for (r, list) in p.iter().enumerate() {
                let mut seen = vec![false; n];
                for &j in list {
                    if j >= n {
                        return Err(Error::Fusion(format!(
                            "view {r}: source view {j} does not exist ({n} views)"
                        )));
                    }
                    if j == r {
                        return Err(Error::Fusion(format!("view {r}: lists itself as a source view")));
                    }
                    if seen[j] {
                        return Err(Error::Fusion(format!("view {r}: source view {j} listed twice")));
                    }
                    seen[j] = true;
                }
                out.push(list.clone());
            }
            Ok(out)
        }
    }
}

/// The same view twice would agree with itself and give each of its points twice (every fusion
/// prepares its views through [`prepare_views`], which checks this first).
fn check_views_once(views: &[FusionView]) -> Result<()> {
    let mut seen = std::collections::HashMap::new();
    for (i, v) in views.iter().enumerate() {
        if v.name.is_empty() {
            continue;
        }
        if let Some(first) = seen.insert(v.name.as_str(), i) {
            return Err(Error::Fusion(format!(
                "view {} is given twice (depth maps {first} and {i}); give each view's depth map once",
                v.name
            )));
        }
    }
    Ok(())
}

/// Run the given method (see [`fuse_gipuma`] and [`fuse_consistency`]).
pub fn fuse(views: &[FusionView], pairs: Option<&[Vec<usize>]>, method: &FusionMethod) -> Result<FusedCloud> {
    match method {
        FusionMethod::Gipuma(o) => fuse_gipuma(views, pairs, o),
        FusionMethod::Consistency(o) => fuse_consistency(views, pairs, o),
    }
}

/// [`fuse`], also recording which views and pixels confirmed each point ([`FusedCloud::tracks`]);
/// the points, normals, colours and origins are those of [`fuse`], bit for bit.
pub fn fuse_with_tracks(
    views: &[FusionView],
    pairs: Option<&[Vec<usize>]>,
    method: &FusionMethod,
) -> Result<FusedCloud> {
    match method {
        FusionMethod::Gipuma(o) => gipuma::fuse_gipuma_impl(views, pairs, o, true),
        FusionMethod::Consistency(o) => consistency::fuse_consistency_impl(views, pairs, o, true),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn others_default_and_pairs() {
        assert_eq!(resolve_others(3, None).unwrap(), vec![vec![1, 2], vec![0, 2], vec![0, 1]]);
        let p = vec![vec![2], vec![0], vec![1, 0]];
        assert_eq!(resolve_others(3, Some(&p)).unwrap(), p);
        assert!(resolve_others(3, Some(&p[..2])).is_err());
        assert!(resolve_others(2, Some(&[vec![0], vec![0]])).unwrap_err().to_string().contains("itself"));
        assert!(resolve_others(2, Some(&[vec![5], vec![0]])).is_err());
        assert!(resolve_others(3, Some(&[vec![1, 1], vec![0], vec![0]]))
            .unwrap_err()
            .to_string()
            .contains("twice"));
    }
}
