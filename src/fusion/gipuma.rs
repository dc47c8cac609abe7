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
//!    its colour the rounded mean colour and its normal the normalised sum of their normals. Every
//!    agreeing pixel `q` of every view `j` is then marked used, so it is never a reference pixel
//!    when `j`'s turn comes. A rejected point marks nothing.
//!
//! # Parallelism and determinism
//!
//! Within the pass of reference view `r`, the only marks read are those of view `r` (step "not
//! marked used"), and the only marks written are those of views `j != r`. Marks are only ever set,
//! never cleared. So during `r`'s pass the marks of `r` are exactly those left by the passes of
//! views `0..r` (the immutable snapshot of `r`'s marks at the start of the pass), every pixel's
//! result is a pure function of that snapshot and the depth maps, and the marks written form a set
//! union whose value does not depend on the order of the writes. Pixels of `r` are therefore
//! processed in parallel, writing marks of other views with relaxed atomic stores while they run,
//! and the per-tile point lists are concatenated in a fixed order. The cloud (point order included) and
//! the marks after each pass equal those of a sequential pixel-by-pixel run, for any number of
//! threads. The pass of `r + 1` starts after every write of the pass of `r` has finished (rayon's
//! join gives the needed happens-before).
//!
//! The work items are tiles of [`super::TILE`] x [`super::TILE`] pixels (compact footprints in the
//! other views keep their depth maps in cache); points are emitted tile by tile in raster order of
//! the tiles, and in raster order within a tile. The disparity test is evaluated as
//! `f*b*|d_j - d_proj| < disp_thresh * d_proj * d_j` (the same inequality without divisions).

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use rayon::prelude::*;

use super::geometry::nearest_pixel;
use super::options::GipumaOptions;
use super::{prepare_views, resolve_others, tiles, Accumulator, Tile, TILE, FusedCloud, FusionView, PointBatch, PointOrigin, PreparedView, ViewSummary};
use crate::error::Result;

/// One other view checked from the current reference view.
struct Link<'a> {
    other: &'a PreparedView<'a>,
    used: &'a [AtomicBool],
    /// `f * b`: reference focal length times baseline.
    fb: f64,
}

/// Gipuma-style fusion of `views` (see the module documentation for the exact rules).
///
/// `pairs[r]`, when given, restricts the views checked from reference view `r` (fusibile checks
/// every other view, the default).
pub fn fuse_gipuma(views: &[FusionView], pairs: Option<&[Vec<usize>]>, opts: &GipumaOptions) -> Result<FusedCloud> {
    opts.validate()?;
    let start = Instant::now();
    let prepared = prepare_views(views, &opts.prob_thresholds)?;
    let others = resolve_others(views.len(), pairs)?;
    let max_others = others.iter().map(Vec::len).max().unwrap_or(0);
    if opts.num_consistent > max_others {
        tracing::warn!(
            num_consistent = opts.num_consistent,
            max_other_views = max_others,
            "num_consistent exceeds the number of other views: no point can be kept"
        );
    }
    let cos_normal = opts.normal_thresh_deg.map(|deg| (deg as f64).to_radians().cos());
    let disp_thresh = opts.disp_thresh as f64;
    let used: Vec<Vec<AtomicBool>> =
        prepared.iter().map(|p| (0..p.width * p.height).map(|_| AtomicBool::new(false)).collect()).collect();

    let mut cloud = FusedCloud::empty("gipuma");
    let mut summaries = Vec::with_capacity(views.len());
    for (r, refv) in prepared.iter().enumerate() {
        let t0 = Instant::now();
        let links: Vec<Link<'_>> = others[r]
            .iter()
            .map(|&j| Link { other: &prepared[j], used: &used[j], fb: refv.geom.fx * refv.geom.baseline(&prepared[j].geom) })
            .collect();
        let used_r = &used[r];
        let params = Params { disp_thresh, cos_normal, num_consistent: opts.num_consistent };
        let rows: Vec<PointBatch> = tiles(refv.width, refv.height)
            .into_par_iter()
            .map_init(|| Scratch::new(links.len()), |scratch, tile| fuse_tile(r, refv, used_r, &links, tile, &params, scratch))
            .collect();
        let mut summary = ViewSummary { name: views[r].name.clone(), valid_pixels: 0, skipped_used: 0, kept: 0 };
        for row in rows {
            summary.valid_pixels += row.valid;
            summary.skipped_used += row.skipped_used;
            summary.kept += row.points.len();
            cloud.append(row);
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

struct Params {
    disp_thresh: f64,
    cos_normal: Option<f64>,
    num_consistent: usize,
}

/// Per-thread buffers of [`fuse_tile`], indexed by the pixel's position `k` in the tile.
struct Scratch {
    /// Tile positions of the pixels that are reference candidates (depth, not used), raster order.
    active: Vec<u16>,
    pos: Vec<[f64; 3]>,
    acc: Vec<Accumulator>,
    /// Per link: `(k, q)` for each candidate that view agrees with, `q` its pixel in that view.
    agree: Vec<Vec<(u16, u32)>>,
}

impl Scratch {
    fn new(links: usize) -> Self {
        let n = TILE * TILE;
        Self {
            active: Vec::with_capacity(n),
            pos: vec![[0.0; 3]; n],
            acc: vec![Accumulator::zero(); n],
            agree: (0..links).map(|_| Vec::with_capacity(n)).collect(),
        }
    }
}

/// Fuse the candidates of one tile. Views are the outer loop (the tile's footprint in one view
/// stays in cache while all candidates are checked against it); each candidate still receives the
/// contributions of the views in list order, so sums are those of the per-pixel loop.
fn fuse_tile(
    r: usize,
    refv: &PreparedView<'_>,
    used_r: &[AtomicBool],
    links: &[Link<'_>],
    tile: Tile,
    params: &Params,
    s: &mut Scratch,
) -> PointBatch {
    let mut out = PointBatch::default();
    let w = refv.width;
    let tw = tile.x1 - tile.x0;
    let ref_depth: &[f32] = &refv.depth;
    s.active.clear();
    for y in tile.y0..tile.y1 {
        for x in tile.x0..tile.x1 {
            let idx = y * w + x;
            let d = ref_depth[idx];
            if d <= 0.0 {
                continue;
            }
            out.valid += 1;
            if used_r[idx].load(Ordering::Relaxed) {
                out.skipped_used += 1;
                continue;
            }
            let k = (y - tile.y0) * tw + (x - tile.x0);
            let p = refv.geom.back_project(x as f64, y as f64, d as f64);
            s.pos[k] = p;
            s.acc[k] = Accumulator::new(refv, idx, p);
            s.active.push(k as u16);
        }
    }
    if s.active.is_empty() {
        return out;
    }
    let idx_of = |k: usize| (tile.y0 + k / tw) * w + tile.x0 + k % tw;
    for (li, link) in links.iter().enumerate() {
        let o = link.other;
        let depth: &[f32] = &o.depth;
        let agree = &mut s.agree[li];
        agree.clear();
        for &k in &s.active {
            let k = k as usize;
            let p = &s.pos[k];
            let (u, v, d_proj) = o.geom.project(p);
            if d_proj <= 0.0 {
                continue;
            }
            let Some((qx, qy)) = nearest_pixel(u, v, o.width, o.height) else {
                continue;
            };
            let q = qy * o.width + qx;
            let d_j = depth[q];
            if d_j <= 0.0 {
                continue;
            }
            let d_j = d_j as f64;
            // |f*b/d_proj - f*b/d_j| < t, multiplied through by d_proj * d_j > 0.
            if link.fb * (d_j - d_proj).abs() >= params.disp_thresh * d_proj * d_j {
                continue;
            }
            if let Some(cos_t) = params.cos_normal {
                if !normals_agree(&refv.normal(idx_of(k)), &o.normal(q), cos_t) {
                    continue;
                }
            }
            let pj = o.geom.back_project(qx as f64, qy as f64, d_j);
            s.acc[k].add(o, q, pj);
            agree.push((k as u16, q as u32));
        }
    }
    let keep = |acc: &Accumulator| (acc.pixels as usize - 1) >= params.num_consistent;
    for &k in &s.active {
        let k = k as usize;
        let acc = &s.acc[k];
        if keep(acc) {
            let (x, y) = (tile.x0 + k % tw, tile.y0 + k / tw);
            let origin = PointOrigin { view: r as u32, x: x as u32, y: y as u32, num_consistent: acc.pixels - 1 };
            out.push_mean(acc, origin);
        }
    }
    for (li, link) in links.iter().enumerate() {
        for &(k, q) in &s.agree[li] {
            if keep(&s.acc[k as usize]) {
                // Only views j != r are written; see the module documentation.
                link.used[q as usize].store(true, Ordering::Relaxed);
            }
        }
    }
    out
}

/// Angle between two normals below the threshold (`cos(angle) > cos_t`); zero normals never agree.
#[inline(always)]
fn normals_agree(a: &[f32; 3], b: &[f32; 3], cos_t: f64) -> bool {
    let dot = a[0] as f64 * b[0] as f64 + a[1] as f64 * b[1] as f64 + a[2] as f64 * b[2] as f64;
    let na = (a[0] as f64 * a[0] as f64 + a[1] as f64 * a[1] as f64 + a[2] as f64 * a[2] as f64).sqrt();
    let nb = (b[0] as f64 * b[0] as f64 + b[1] as f64 * b[1] as f64 + b[2] as f64 * b[2] as f64).sqrt();
    na > 0.0 && nb > 0.0 && dot > cos_t * na * nb
}
