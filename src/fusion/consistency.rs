//! Geometric-consistency fusion in the MVSNet / Vis-MVSNet style.
//!
//! Every view is a reference in turn and keeps its own points (no used-pixel marking: a surface
//! seen by several views appears once per view). For reference pixel `p = (x, y)` with depth `d`
//! (after the probability filter), `X = back_project_r(p, d)`; for each source view `j` (all other
//! views, or `pairs[r]`):
//!
//! 1. project `X` into `j` at `(u, v)`, in front of `j`;
//! 2. sample `j`'s depth at `(u, v)`: bilinear when the four surrounding pixels are inside the
//!    image and all have a depth, otherwise the nearest pixel's depth when it has one, otherwise `j`
//!    does not agree;
//! 3. `X_j = back_project_j(u, v, d_j)`, projected back into `r` at `(u_r, v_r)` with depth `d_r`;
//! 4. `j` agrees when `|(u_r, v_r) - (x, y)| < reproj_px` and `|d_r - d| / d < rel_depth`.
//!
//! 5. the nearest pixel `q` of `(u, v)` (it has a depth, see 2.) back-projected at its own depth,
//!    `X_q`, must also lie within `rel_depth` of `d` in `r`'s depth.
//!
//! Steps 1-4 are MVSNet's check (bilinear sampling, as its `cv2.remap`). Step 5 is ours: the points
//! averaged are the depth maps' own pixels, so that a bilinear sample mixing the two sides of a depth
//! edge (which can pass a 1 % test) never moves a fused point off the surfaces.
//!
//! The pixel is kept when at least `min_views` sources agree; the point is the mean of `X` and the
//! agreeing `X_q`, its colour the rounded mean over `p` and the agreeing `q`, its normal that of
//! `p` (as in Gipuma fusion). Tiles of the reference view are processed in parallel and concatenated in raster
//! order of the tiles (raster order within a tile), so the output does not depend on the number of
//! threads.

use std::time::Instant;

use rayon::prelude::*;

use super::geometry::nearest_pixel;
use super::options::ConsistencyOptions;
use super::{
    prepare_views, resolve_others, tiles, FusedCloud, FusionView, PointBatch, PointOrigin, PreparedView,
    Sums, Tile, TrackElement, Tracks, ViewSummary,
};
use crate::error::Result;

/// Consistency fusion of `views` (see the module documentation for the exact rules).
pub fn fuse_consistency(
    views: &[FusionView],
    pairs: Option<&[Vec<usize>]>,
    opts: &ConsistencyOptions,
) -> Result<FusedCloud> {
    fuse_consistency_impl(views, pairs, opts, false)
}

/// [`fuse_consistency`], with [`FusedCloud::tracks`] recorded when `record_tracks`.
pub(super) fn fuse_consistency_impl(
    views: &[FusionView],
    pairs: Option<&[Vec<usize>]>,
    opts: &ConsistencyOptions,
    record_tracks: bool,
) -> Result<FusedCloud> {
    opts.validate()?;
    let start = Instant::now();
    let prepared = prepare_views(views, &opts.prob_thresholds, false)?;
    let others = resolve_others(views.len(), pairs)?;
    let reproj = opts.reproj_px as f64;
    let rel = opts.rel_depth as f64;

    let mut cloud = FusedCloud::empty("consistency");
    if record_tracks {
        cloud.tracks = Some(Tracks::default());
    }
    let mut summaries = Vec::with_capacity(views.len());
    for (r, refv) in prepared.iter().enumerate() {
        let sources: Vec<&PreparedView<'_>> = others[r].iter().map(|&j| &prepared[j]).collect();
        let parts: Vec<PointBatch> = tiles(refv.width, refv.height)
            .into_par_iter()
            .map(|tile| {
                consistency_tile(
                    r,
                    refv,
                    &sources,
                    &others[r],
                    tile,
                    reproj,
                    rel,
                    opts.min_views,
                    record_tracks,
                )
            })
            .collect();
        let mut summary =
            ViewSummary { name: views[r].name.clone(), valid_pixels: 0, skipped_used: 0, kept: 0 };
        for part in parts {
            summary.valid_pixels += part.valid;
            summary.kept += part.points.len();
            cloud.append(part)?;
        }
        tracing::debug!(view = r, name = %summary.name, valid = summary.valid_pixels, kept = summary.kept, "consistency: view fused");
        summaries.push(summary);
    }
    cloud.finish(summaries, start.elapsed());
    tracing::info!(
        points = cloud.len(),
        seconds = cloud.summary.elapsed.as_secs_f64(),
        "consistency fusion done"
    );
    Ok(cloud)
}

#[allow(clippy::too_many_arguments)]
fn consistency_tile(
    r: usize,
    refv: &PreparedView<'_>,
    sources: &[&PreparedView<'_>],
    source_ids: &[usize],
    tile: Tile,
    reproj: f64,
    rel: f64,
    min_views: usize,
    record_tracks: bool,
) -> PointBatch {
    let mut out = PointBatch::default();
    let w = refv.width;
    let reproj2 = reproj * reproj;
    for (x, y) in (tile.y0..tile.y1).flat_map(|y| (tile.x0..tile.x1).map(move |x| (x, y))) {
        let yf = y as f64;
        let idx = y * w + x;
        let d = refv.depth[idx];
        if d <= 0.0 {
            continue;
        }
        out.valid += 1;
        let d = d as f64;
        let xf = x as f64;
        let p = refv.geom.back_project(xf, yf, d);
        let mut acc = Sums::default();
        acc.add(&p, color(refv, idx));
        let mut count = 0usize;
        let track_start = out.track_elements.len();
        if record_tracks {
            out.track_elements.push(TrackElement { view: r as u32, x: x as u32, y: y as u32 });
        }
        for (s, &sid) in sources.iter().zip(source_ids) {
            let (u, v, d_proj) = s.geom.project(&p);
            if d_proj <= 0.0 {
                continue;
            }
            let Some(d_j) = sample_depth(s, u, v) else {
                continue;
            };
            let pj = s.geom.back_project(u, v, d_j);
            let (ur, vr, dr) = refv.geom.project(&pj);
            if dr <= 0.0 {
                continue;
            }
            let (du, dv) = (ur - xf, vr - yf);
            let agrees = du * du + dv * dv < reproj2 && (dr - d).abs() / d < rel;
            if !agrees {
                continue;
            }
            // The point averaged is the nearest pixel's own back-projection (a point of the depth
            // map, not one interpolated across a depth edge); it must agree in depth as well.
            // `sample_depth` succeeded, so the nearest pixel is inside the image and has a depth.
            let Some((qx, qy)) = nearest_pixel(u, v, s.width, s.height) else {
                continue;
            };
            let q = qy * s.width + qx;
            let pq = s.geom.back_project(qx as f64, qy as f64, s.depth[q] as f64);
            let dq = refv.geom.depth_of(&pq);
            let close = (dq - d).abs() / d < rel;
            if !close {
                continue;
            }
            acc.add(&pq, color(s, q));
            count += 1;
            if record_tracks {
                out.track_elements.push(TrackElement { view: sid as u32, x: qx as u32, y: qy as u32 });
            }
        }
        if count >= min_views {
            out.push_mean(
                &acc,
                refv.normal(idx),
                PointOrigin { view: r as u32, x: x as u32, y: y as u32, num_consistent: count as u32 },
            );
            if record_tracks {
                out.track_lens.push((count + 1) as u32);
            }
        } else {
            out.track_elements.truncate(track_start);
        }
    }
    out
}

#[inline(always)]
fn color(v: &PreparedView<'_>, idx: usize) -> [u32; 3] {
    let c = v.color(idx);
    [c[0] as u32, c[1] as u32, c[2] as u32]
}

/// Depth of `view` at the image point `(u, v)` (bilinear, or nearest at holes and borders).
#[inline]
fn sample_depth(view: &PreparedView<'_>, u: f64, v: f64) -> Option<f64> {
    let (w, h) = (view.width, view.height);
    let (qx, qy) = nearest_pixel(u, v, w, h)?;
    let x0 = u.floor();
    let y0 = v.floor();
    if x0 >= 0.0 && y0 >= 0.0 && (x0 as usize) + 1 < w && (y0 as usize) + 1 < h {
        let (ix, iy) = (x0 as usize, y0 as usize);
        let i = iy * w + ix;
        let d00 = view.depth[i];
        let d01 = view.depth[i + 1];
        let d10 = view.depth[i + w];
        let d11 = view.depth[i + w + 1];
        if d00 > 0.0 && d01 > 0.0 && d10 > 0.0 && d11 > 0.0 {
            let fx = u - x0;
            let fy = v - y0;
            let top = d00 as f64 * (1.0 - fx) + d01 as f64 * fx;
            let bottom = d10 as f64 * (1.0 - fx) + d11 as f64 * fx;
            return Some(top * (1.0 - fy) + bottom * fy);
        }
    }
    let d = view.depth[qy * w + qx];
    (d > 0.0).then_some(d as f64)
}
