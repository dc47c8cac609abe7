//! Gipuma-style fusion with the semantics of fusibile (spec section 7).
//!
//! Reference views are processed in index order. For reference view `r`, each pixel `p` that has a
//! depth `d` (after the probability filter) and is not marked *used*:
//!
//! 1. `X = back_project_r(p, d)`.
//! 2. For every other view `j` (all other views, or `pairs[r]` when given), in list order: project
//!    `X` into `j`, giving `(u, v)` and the depth `d_proj` of `X` in `j`; it must lie in front of `j`
//!    and its nearest pixel `q = (floor(u + 0.5), floor(v + 0.5))` inside `j`'s image, and `j` must
//!    have a depth `d_j` at `q`. With `f` the reference focal length in pixels (`K_r[0][0]`) and `b`
//!    the distance between the centres of `r` and `j`, `j` agrees when
//!    `|f*b/d_proj - f*b/d_j| < disp_thresh` and, with the normal check on, the angle between the
//!    normals of `p` and `q` is below `normal_thresh` (a pixel without a normal fails the check).
//!    Whether `q` is already used does not matter.
//! 3. With `n` agreeing views, the point is kept when `n >= num_consistent`: its position is the
//!    mean of `X` and the back-projections of the agreeing pixels `q` (each at its own depth `d_j`),
//!    its colour the rounded mean colour and its normal the reference pixel's normal. Every
//!    agreeing pixel `q` of every view `j` is then marked used, so it is never a reference pixel
//!    when `j`'s turn comes. A rejected point marks nothing.
//!
//! # Parallelism and determinism
//!
//! Within the pass of reference view `r`, the only marks read are those of view `r` (step "not
//! marked used"), and the only marks written are those of views `j != r`; marks are only ever set,
//! never cleared. So during `r`'s pass the marks of `r` never change: they are the snapshot left by
//! the passes of views `0..r`. Every pixel's result (kept or not, position, colour, normal, count,
//! the pixels it marks) is therefore a pure function of that snapshot and the depth maps, and the
//! marks written during the pass form a set union whose value does not depend on the order of the
//! writes. This is exactly the "compute against an immutable snapshot of the used masks, then
//! apply the marks" scheme, with the marks applied while the pass runs instead of afterwards, which
//! gives the same result because nothing reads them before the pass ends.
//!
//! Consequently the pixels of `r` are processed in parallel (rayon, tiles of [`super::TILE_W`] x
//! [`super::TILE_H`] pixels), marks of other views are set with relaxed atomic stores, and the
//! per-tile point lists are concatenated in a fixed order: tiles in raster order, pixels in raster
//! order within a tile. The points (values and order) and the marks after every pass are the same
//! for any number of threads, and equal, point for point, those of a sequential run that visits the
//! pixels in that order (a plain raster-order run gives the same points, in a different order).
//! The pass of `r + 1` starts after every write of the pass of `r` has finished (the end of rayon's
//! parallel collect gives the needed happens-before).
//!
//! Tiles keep the footprint of the work in each other view compact (cache-friendly); within a tile
//! the other views are the outer loop. The disparity test is evaluated as
//! `f*b*|d_j - d_proj| < disp_thresh * d_proj * d_j` (the same inequality without divisions).

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use rayon::prelude::*;

use super::geometry::nearest_pixel;
use super::options::GipumaOptions;
use super::{
    prepare_views, resolve_others, tiles, FusedCloud, FusionView, PointBatch, PointOrigin, PreparedView,
    Sums, Tile, TrackElement, Tracks, ViewSummary, TILE,
};
use crate::error::Result;

/// One other view checked from the current reference view.
pub(super) struct Link<'a> {
    /// Index of the other view in the fusion input.
    pub(super) view: u32,
    pub(super) other: &'a PreparedView<'a>,
    /// The other view's depth and colour packed per pixel (see [`pack_texels`]).
    pub(super) texels: &'a [u64],
    pub(super) used: &'a [AtomicBool],
    /// A part of the cloud only ([`super::parts`]): the other view's *unsure* marks, set by points
    /// whose own used-mark this part cannot decide.
    pub(super) unsure: Option<&'a [AtomicBool]>,
    /// `f * b`: reference focal length times baseline.
    pub(super) fb: f64,
}

/// Depth (f32 bits, low 32 bits) and RGB (bits 32..56) of every pixel, so that a check reads one
/// cache line of the other view instead of two.
pub(super) fn pack_texels(v: &PreparedView<'_>) -> Result<Vec<u64>> {
    let mut out = crate::limits::try_filled(v.width * v.height, 0u64, || {
        format!("fusing a depth map of {}x{}: its packed depths and colours", v.width, v.height)
    })?;
    out.par_chunks_mut(v.width).enumerate().for_each(|(y, row)| {
        for (x, t) in row.iter_mut().enumerate() {
            let i = y * v.width + x;
            let c = v.color(i);
            *t =
                v.depth[i].to_bits() as u64 | (c[0] as u64) << 32 | (c[1] as u64) << 40 | (c[2] as u64) << 48;
        }
    });
    Ok(out)
}

/// The used-marks of view `view`, one per pixel of its `pixels`.
pub(super) fn used_marks(pixels: usize, view: usize) -> Result<Vec<AtomicBool>> {
    crate::limits::try_from_fn(
        pixels,
        || AtomicBool::new(false),
        || format!("the used-marks of view {view} ({pixels} pixels)"),
    )
}

#[inline(always)]
fn texel_depth(t: u64) -> f32 {
    f32::from_bits(t as u32)
}

#[inline(always)]
fn texel_color(t: u64) -> [u32; 3] {
    [(t >> 32) as u32 & 0xff, (t >> 40) as u32 & 0xff, (t >> 48) as u32 & 0xff]
}

/// Gipuma-style fusion of `views` (see the module documentation for the exact rules).
///
/// `pairs[r]`, when given, restricts the views checked from reference view `r` (fusibile checks
/// every other view, the default).
pub fn fuse_gipuma(
    views: &[FusionView],
    pairs: Option<&[Vec<usize>]>,
    opts: &GipumaOptions,
) -> Result<FusedCloud> {
    fuse_gipuma_impl(views, pairs, opts, false)
}

/// [`fuse_gipuma`], with [`FusedCloud::tracks`] recorded when `record_tracks`.
pub(super) fn fuse_gipuma_impl(
    views: &[FusionView],
    pairs: Option<&[Vec<usize>]>,
    opts: &GipumaOptions,
    record_tracks: bool,
) -> Result<FusedCloud> {
    opts.validate()?;
    let start = Instant::now();
    let prepared = prepare_views(views, &opts.prob_thresholds, opts.normal_thresh_deg.is_some())?;
    let others = resolve_others(views.len(), pairs)?;
    let max_others = others.iter().map(Vec::len).max().unwrap_or(0);
    if opts.num_consistent > max_others {
        tracing::warn!(
            num_consistent = opts.num_consistent,
            max_other_views = max_others,
            "num_consistent exceeds the number of other views: no point can be kept"
        );
    }
    let params = Params::new(opts, record_tracks);
    let texels: Vec<Vec<u64>> = prepared.iter().map(pack_texels).collect::<Result<_>>()?;
    let used: Vec<Vec<AtomicBool>> =
        prepared.iter().enumerate().map(|(i, p)| used_marks(p.width * p.height, i)).collect::<Result<_>>()?;

    let mut cloud = FusedCloud::empty("gipuma");
    if record_tracks {
        cloud.tracks = Some(Tracks::default());
    }
    let mut summaries = Vec::with_capacity(views.len());
    for (r, refv) in prepared.iter().enumerate() {
        let t0 = Instant::now();
        let links: Vec<Link<'_>> = others[r]
            .iter()
            .map(|&j| Link {
                view: j as u32,
                other: &prepared[j],
                texels: &texels[j],
                used: &used[j],
                unsure: None,
                fb: refv.geom.fx * refv.geom.baseline(&prepared[j].geom),
            })
            .collect();
        let used_r = &used[r];
        let parts: Vec<PointBatch> = tiles(refv.width, refv.height)
            .into_par_iter()
            .map_init(
                || Scratch::new(links.len()),
                |scratch, tile| fuse_tile(r, refv, &texels[r], used_r, &links, tile, &params, None, scratch),
            )
            .collect();
        let mut summary =
            ViewSummary { name: views[r].name.clone(), valid_pixels: 0, skipped_used: 0, kept: 0 };
        for part in parts {
            summary.valid_pixels += part.valid;
            summary.skipped_used += part.skipped_used;
            summary.kept += part.points.len();
            cloud.append(part)?;
        }
        tracing::debug!(
            view = r,
            name = %summary.name,
            valid = summary.valid_pixels,
            skipped_used = summary.skipped_used,
            kept = summary.kept,
            seconds = t0.elapsed().as_secs_f64(),
            "gipuma: reference view fused"
        );
        summaries.push(summary);
    }
    cloud.finish(summaries, start.elapsed());
    tracing::info!(points = cloud.len(), seconds = cloud.summary.elapsed.as_secs_f64(), "gipuma fusion done");
    Ok(cloud)
}

pub(super) struct Params {
    pub(super) disp_thresh: f64,
    pub(super) cos_normal: Option<f64>,
    pub(super) num_consistent: usize,
    pub(super) record_tracks: bool,
}

impl Params {
    pub(super) fn new(opts: &GipumaOptions, record_tracks: bool) -> Self {
        Self {
            disp_thresh: opts.disp_thresh as f64,
            cos_normal: opts.normal_thresh_deg.map(|deg| (deg as f64).to_radians().cos()),
            num_consistent: opts.num_consistent,
            record_tracks,
        }
    }
}

/// What a part of the cloud ([`super::parts`]) adds to the pass of one reference view: only
/// candidates whose back-projection `X` has `X[axis]` in `[lo, hi]` are fused (the part's slab
/// widened by its margin), and only those in `[own_lo, own_hi)` are output.
///
/// A candidate is *unsure* when its used-mark may depend on candidates outside `[lo, hi]`: it
/// carries an unsure mark, or a point that could mark it (any candidate of a view checked against
/// this one, by the disparity test) could lie outside `[lo, hi]`. Such a point lies within
/// [`PartPass::reach`] of `X[axis]`. Unsure candidates that are kept set unsure marks, never used
/// marks; an unsure candidate that is owned and kept is counted in [`PointBatch::unresolved`].
pub(super) struct PartPass<'a> {
    pub(super) axis: usize,
    pub(super) lo: f64,
    pub(super) hi: f64,
    pub(super) own_lo: f64,
    pub(super) own_hi: f64,
    /// The reference view's unsure marks.
    pub(super) unsure_r: &'a [AtomicBool],
    /// The smallest `f * b` of the views whose lists hold this view (`INFINITY`: none, nothing can
    /// mark this view), `f` their focal length, `b` the baseline to this view.
    pub(super) fb_min: f64,
    /// `disp_thresh`.
    pub(super) t: f64,
    /// `0.5 * (|M[axis][0]| + |M[axis][1]|)` with `M = R^T K^-1` of the reference view: how far
    /// `X[axis]` moves per unit depth across half a pixel.
    pub(super) lateral: f64,
    /// The reference camera centre's `axis` coordinate.
    pub(super) center: f64,
}

impl PartPass<'_> {
    /// An upper bound on `|X'[axis] - X[axis]|` for every point `X'` whose checks could mark the
    /// pixel at depth `d` with back-projection `X`: `X'` projects into that pixel's square with a
    /// depth `d'` where `fb |d - d'| < t d d'`, so `d' < d fb / (fb - t d)` and
    /// `|d' - d| < t d^2 / (fb - t d)`; infinite when `fb <= t d` (then any `d'` beyond passes).
    #[inline(always)]
    pub(super) fn reach(&self, d: f64, x_axis: f64) -> f64 {
        if self.fb_min == f64::INFINITY {
            return 0.0;
        }
        let den = self.fb_min - self.t * d;
        if den <= 0.0 {
            return f64::INFINITY;
        }
        let along = (x_axis - self.center).abs() / d;
        let bound = (self.t * d * d * along + d * self.fb_min * self.lateral) / den;
        // Rounding slack: the bound only has to be at least the true distance.
        bound * (1.0 + 1e-6) + 1e-9 * (x_axis.abs() + d)
    }
}

/// A projection of a candidate into the other view whose nearest pixel is inside it.
#[derive(Debug, Clone, Copy)]
struct Hit {
    k: u16,
    qx: u32,
    qy: u32,
    d_proj: f64,
}

/// Per-thread buffers of [`fuse_tile`], indexed by the candidate's position `k` in the tile.
pub(super) struct Scratch {
    /// Tile positions of the pixels that are reference candidates (depth, not used), raster order.
    active: Vec<u16>,
    pos: Vec<[f64; 3]>,
    sums: Vec<Sums>,
    hits: Vec<Hit>,
    gathered: Vec<u64>,
    /// Per link: `(k, q)` for each candidate that view agrees with, `q` its pixel in that view.
    agree: Vec<Vec<(u16, u32)>>,
    /// With tracks: where candidate `k`'s track starts in the tile's elements, and how many are filled.
    track_at: Vec<u32>,
    /// A part only: whether candidate `k` is unsure ([`PartPass`]).
    unsure: Vec<bool>,
}

impl Scratch {
    pub(super) fn new(links: usize) -> Self {
        let n = TILE;
        Self {
            active: Vec::with_capacity(n),
            pos: vec![[0.0; 3]; n],
            sums: vec![Sums::default(); n],
            hits: Vec::with_capacity(n),
            gathered: Vec::with_capacity(n),
            agree: (0..links).map(|_| Vec::with_capacity(n)).collect(),
            track_at: Vec::new(),
            unsure: vec![false; n],
        }
    }
}

/// Fuse the candidates of one tile.
///
/// Views are the outer loop, so the tile's footprint in one view stays in cache while all
/// candidates are checked against it, and for each view the projections are computed first and
/// the other view's texels then gathered in one branch-free loop (independent loads overlap).
/// Each candidate still receives the contributions of the views in list order, so its sums are
/// those of a pixel-by-pixel loop.
#[allow(clippy::too_many_arguments)]
pub(super) fn fuse_tile(
    r: usize,
    refv: &PreparedView<'_>,
    ref_texels: &[u64],
    used_r: &[AtomicBool],
    links: &[Link<'_>],
    tile: Tile,
    params: &Params,
    part: Option<&PartPass<'_>>,
    s: &mut Scratch,
) -> PointBatch {
    let mut out = PointBatch::default();
    let w = refv.width;
    let tw = tile.x1 - tile.x0;
    s.active.clear();
    for y in tile.y0..tile.y1 {
        for x in tile.x0..tile.x1 {
            let idx = y * w + x;
            let t = ref_texels[idx];
            let d = texel_depth(t);
            if d <= 0.0 {
                continue;
            }
            let k = (y - tile.y0) * tw + (x - tile.x0);
            let p = refv.geom.back_project(x as f64, y as f64, d as f64);
            if let Some(pp) = part {
                let a = p[pp.axis];
                // `!(..)` also drops a NaN coordinate, as no slab holds it.
                if !(a >= pp.lo && a <= pp.hi) {
                    continue;
                }
            }
            out.valid += 1;
            if used_r[idx].load(Ordering::Relaxed) {
                out.skipped_used += 1;
                continue;
            }
            if let Some(pp) = part {
                let a = p[pp.axis];
                let reach = pp.reach(d as f64, a);
                s.unsure[k] =
                    pp.unsure_r[idx].load(Ordering::Relaxed) || !(a - reach >= pp.lo && a + reach <= pp.hi);
            }
            s.pos[k] = p;
            s.sums[k] = Sums::default();
            s.sums[k].add(&p, texel_color(t));
            s.active.push(k as u16);
        }
    }
    if s.active.is_empty() {
        return out;
    }
    let idx_of = |k: usize| (tile.y0 + k / tw) * w + tile.x0 + k % tw;
    for (li, link) in links.iter().enumerate() {
        let o = link.other;
        s.hits.clear();
        for &k in &s.active {
            let (u, v, d_proj) = o.geom.project(&s.pos[k as usize]);
            if d_proj <= 0.0 {
                continue;
            }
            if let Some((qx, qy)) = nearest_pixel(u, v, o.width, o.height) {
                s.hits.push(Hit { k, qx: qx as u32, qy: qy as u32, d_proj });
            }
        }
        s.gathered.clear();
        s.gathered.extend(
            s.hits
                .iter()
                .map(|h| link.texels.get(h.qy as usize * o.width + h.qx as usize).copied().unwrap_or(0)),
        );
        let agree = &mut s.agree[li];
        agree.clear();
        for (h, &t) in s.hits.iter().zip(&s.gathered) {
            let d_j = texel_depth(t);
            if d_j <= 0.0 {
                continue;
            }
            let d_j = d_j as f64;
            let d_proj = h.d_proj;
            // |f*b/d_proj - f*b/d_j| < t, multiplied through by d_proj * d_j > 0.
            if link.fb * (d_j - d_proj).abs() >= params.disp_thresh * d_proj * d_j {
                continue;
            }
            let q = h.qy as usize * o.width + h.qx as usize;
            let k = h.k as usize;
            if let Some(cos_t) = params.cos_normal {
                if !normals_agree(&refv.normal(idx_of(k)), &o.normal(q), cos_t) {
                    continue;
                }
            }
            let pj = o.geom.back_project(h.qx as f64, h.qy as f64, d_j);
            s.sums[k].add(&pj, texel_color(t));
            agree.push((h.k, q as u32));
        }
    }
    let keep = |sums: &Sums| (sums.pixels as usize - 1) >= params.num_consistent;
    if let Some(pp) = part {
        return finish_part_tile(r, refv, links, tile, params, pp, s, out);
    }
    for &k in &s.active {
        let k = k as usize;
        let sums = &s.sums[k];
        if !keep(sums) {
            continue;
        }
        let (x, y) = (tile.x0 + k % tw, tile.y0 + k / tw);
        let origin =
            PointOrigin { view: r as u32, x: x as u32, y: y as u32, num_consistent: sums.pixels - 1 };
        out.push_mean(sums, refv.normal(idx_of(k)), origin);
    }
    if params.record_tracks {
        let sums = &s.sums;
        record_tracks(r, tile, links, &s.active, sums, &s.agree, &mut s.track_at, &mut out, |k| {
            keep(&sums[k])
        });
    }
    for (li, link) in links.iter().enumerate() {
        for &(k, q) in &s.agree[li] {
            if keep(&s.sums[k as usize]) {
                // Only views j != r are written; see the module documentation.
                link.used[q as usize].store(true, Ordering::Relaxed);
            }
        }
    }
    out
}

/// The end of [`fuse_tile`] for a part: the owned, sure, kept candidates become points; kept
/// candidates set used marks when sure, unsure marks otherwise.
#[allow(clippy::too_many_arguments)]
fn finish_part_tile(
    r: usize,
    refv: &PreparedView<'_>,
    links: &[Link<'_>],
    tile: Tile,
    params: &Params,
    pp: &PartPass<'_>,
    s: &mut Scratch,
    mut out: PointBatch,
) -> PointBatch {
    let tw = tile.x1 - tile.x0;
    let w = refv.width;
    let idx_of = |k: usize| (tile.y0 + k / tw) * w + tile.x0 + k % tw;
    let keep = |sums: &Sums| (sums.pixels as usize - 1) >= params.num_consistent;
    // Output: kept, owned and sure.
    let owned = |k: usize| {
        let a = s.pos[k][pp.axis];
        a >= pp.own_lo && a < pp.own_hi
    };
    let emit = |k: usize| keep(&s.sums[k]) && owned(k) && !s.unsure[k];
    for &k in &s.active {
        let k = k as usize;
        let sums = &s.sums[k];
        if !keep(sums) || !owned(k) {
            continue;
        }
        if s.unsure[k] {
            out.unresolved += 1;
            continue;
        }
        let (x, y) = (tile.x0 + k % tw, tile.y0 + k / tw);
        let origin =
            PointOrigin { view: r as u32, x: x as u32, y: y as u32, num_consistent: sums.pixels - 1 };
        out.push_mean(sums, refv.normal(idx_of(k)), origin);
    }
    if params.record_tracks {
        record_tracks(r, tile, links, &s.active, &s.sums, &s.agree, &mut s.track_at, &mut out, emit);
    }
    for (li, link) in links.iter().enumerate() {
        for &(k, q) in &s.agree[li] {
            let k = k as usize;
            if keep(&s.sums[k]) {
                let marks = match link.unsure {
                    Some(u) if s.unsure[k] => u,
                    _ => link.used,
                };
                marks[q as usize].store(true, Ordering::Relaxed);
            }
        }
    }
    out
}

/// The tracks of the tile's points (candidates `k` with `emit(k)`), in the order the points were
/// pushed: the reference pixel, then each agreeing pixel in link order (the pixels [`Sums::add`]
/// averaged).
#[allow(clippy::too_many_arguments)]
fn record_tracks(
    r: usize,
    tile: Tile,
    links: &[Link<'_>],
    active: &[u16],
    sums: &[Sums],
    agree: &[Vec<(u16, u32)>],
    track_at: &mut Vec<u32>,
    out: &mut PointBatch,
    emit: impl Fn(usize) -> bool,
) {
    let tw = tile.x1 - tile.x0;
    track_at.resize(TILE, 0);
    let base = out.track_elements.len();
    let mut total = 0u32;
    for &k in active {
        let k = k as usize;
        if emit(k) {
            let n = sums[k].pixels;
            let (x, y) = (tile.x0 + k % tw, tile.y0 + k / tw);
            out.track_lens.push(n);
            out.track_elements.push(TrackElement { view: r as u32, x: x as u32, y: y as u32 });
            out.track_elements.resize(out.track_elements.len() + n as usize - 1, TrackElement::default());
            track_at[k] = total + 1;
            total += n;
        }
    }
    for (li, link) in links.iter().enumerate() {
        let w = link.other.width as u32;
        for &(k, q) in &agree[li] {
            if emit(k as usize) {
                let at = &mut track_at[k as usize];
                out.track_elements[base + *at as usize] =
                    TrackElement { view: link.view, x: q % w, y: q / w };
                *at += 1;
            }
        }
    }
}

/// Angle between two normals below the threshold (`cos(angle) > cos_t`); zero normals never agree.
#[inline(always)]
fn normals_agree(a: &[f32; 3], b: &[f32; 3], cos_t: f64) -> bool {
    let dot = a[0] as f64 * b[0] as f64 + a[1] as f64 * b[1] as f64 + a[2] as f64 * b[2] as f64;
    let na = (a[0] as f64 * a[0] as f64 + a[1] as f64 * a[1] as f64 + a[2] as f64 * a[2] as f64).sqrt();
    let nb = (b[0] as f64 * b[0] as f64 + b[1] as f64 * b[1] as f64 + b[2] as f64 * b[2] as f64).sqrt();
    na > 0.0 && nb > 0.0 && dot > cos_t * na * nb
}
