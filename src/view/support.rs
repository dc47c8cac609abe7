//! Which depth maps confirm each cloud point, for colouring by confidence: a PLY carries no
//! confidence, so each point is projected into the views' depth maps and takes the highest
//! last-stage confidence among the views whose depth agrees with it (within
//! [`AGREEMENT`] of its depth). Per view, the number of points it confirms is counted too.
//!
//! Points are bucketed in a coarse grid and each view only visits the cells its frustum (between
//! its nearest and farthest valid depth) overlaps, so a survey of hundreds of views costs about
//! the points times the views that see each, not times all views.

use std::sync::atomic::{AtomicU8, Ordering};

use nalgebra::Vector3;
use ndarray::Array2;
use rayon::prelude::*;

use crate::geometry::camera::Camera;

/// Largest relative depth difference for a view to confirm a point.
pub const AGREEMENT: f32 = 0.01;
const GRID: usize = 32;

/// One view's depth map and last-stage confidence (any resolution; read by nearest pixel).
#[derive(Debug, Clone)]
pub struct SupportView {
    /// Camera at the depth map's resolution.
    pub camera: Camera,
    pub depth: Array2<f32>,
    pub confidence: Option<Array2<f32>>,
}

/// Per point the highest confidence (x255) among the views that confirm it (0: none), and per view
/// how many points it confirms.
pub fn point_support(points: &[[f32; 3]], views: &[SupportView]) -> (Vec<u8>, Vec<usize>) {
    let conf: Vec<AtomicU8> = (0..points.len()).map(|_| AtomicU8::new(0)).collect();
    let grid = Grid::new(points);
    let counts = views.par_iter().map(|v| visit_view(points, &grid, v, &conf)).collect();
    (conf.into_iter().map(AtomicU8::into_inner).collect(), counts)
}

struct Grid {
    lo: [f32; 3],
    cell: [f32; 3],
    /// Start of each cell's points in `ids` (GRID^3 + 1 entries).
    start: Vec<usize>,
    ids: Vec<u32>,
}

impl Grid {
    fn new(points: &[[f32; 3]]) -> Self {
        let (lo, hi) = super::lod::bbox(points);
        let cell = std::array::from_fn(|k| if hi[k] > lo[k] { (hi[k] - lo[k]) / GRID as f32 } else { 1.0 });
        let mut g = Self { lo, cell, start: vec![0; GRID * GRID * GRID + 1], ids: Vec::new() };
        let cells: Vec<Option<usize>> = points.iter().map(|p| g.cell_of(p)).collect();
        for c in cells.iter().flatten() {
            g.start[c + 1] += 1;
        }
        for i in 0..GRID * GRID * GRID {
            g.start[i + 1] += g.start[i];
        }
        let mut fill = g.start.clone();
        g.ids = vec![0; g.start[GRID * GRID * GRID]];
        for (i, c) in cells.iter().enumerate() {
            if let Some(c) = c {
                g.ids[fill[*c]] = i as u32;
                fill[*c] += 1;
            }
        }
        g
    }

    fn coord(&self, v: f32, k: usize) -> usize {
        (((v - self.lo[k]) / self.cell[k]).floor().max(0.0) as usize).min(GRID - 1)
    }

    fn cell_of(&self, p: &[f32; 3]) -> Option<usize> {
        p.iter().all(|v| v.is_finite()).then(|| {
            let [x, y, z] = std::array::from_fn(|k| self.coord(p[k], k));
            (x * GRID + y) * GRID + z
        })
    }
}

fn visit_view(points: &[[f32; 3]], grid: &Grid, v: &SupportView, conf: &[AtomicU8]) -> usize {
    let (h, w) = v.depth.dim();
    let valid = v.depth.iter().copied().filter(|d| d.is_finite() && *d > 0.0);
    let (dmin, dmax) = valid.fold((f32::INFINITY, 0.0f32), |(a, b), d| (a.min(d), b.max(d)));
    if dmin > dmax {
        return 0;
    }
    // The frustum's box: the image corners at the nearest and farthest valid depth.
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for (x, y) in [(0.0, 0.0), (w as f64, 0.0), (0.0, h as f64), (w as f64, h as f64)] {
        // Grown by the agreement on both sides: a point that far off the depth still counts.
        for d in
            [f64::from(dmin) * (1.0 - f64::from(AGREEMENT)), f64::from(dmax) * (1.0 + f64::from(AGREEMENT))]
        {
            let p = v.camera.back_project(x, y, d);
            for k in 0..3 {
                lo[k] = lo[k].min(p[k] as f32);
                hi[k] = hi[k].max(p[k] as f32);
            }
        }
    }
    let range = |k: usize| grid.coord(lo[k], k)..=grid.coord(hi[k], k);
    let (ch, cw) = v.confidence.as_ref().map_or((h, w), |c| c.dim());
    let mut count = 0;
    for cx in range(0) {
        for cy in range(1) {
            for cz in range(2) {
                let c = (cx * GRID + cy) * GRID + cz;
                for &i in &grid.ids[grid.start[c]..grid.start[c + 1]] {
                    let p = points[i as usize];
                    let (u, vv, z) =
                        v.camera.project(&Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])));
                    if z <= 0.0 || u < 0.0 || vv < 0.0 || u >= w as f64 || vv >= h as f64 {
                        continue;
                    }
                    let (px, py) = (u as usize, vv as usize);
                    let d = v.depth[[py, px]];
                    if !(d.is_finite() && d > 0.0) || (d - z as f32).abs() > AGREEMENT * z as f32 {
                        continue;
                    }
                    count += 1;
                    let q = v.confidence.as_ref().map_or(255, |cm| {
                        let c = cm[[(py * ch / h).min(ch - 1), (px * cw / w).min(cw - 1)]];
                        if c.is_finite() {
                            (c.clamp(0.0, 1.0) * 255.0).round() as u8
                        } else {
                            0
                        }
                    });
                    conf[i as usize].fetch_max(q, Ordering::Relaxed);
                }
            }
        }
    }
    count
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Matrix4};

    #[test]
    fn points_on_the_depth_map_are_confirmed_with_its_confidence() {
        // A camera at the origin looking down +z at a plane at depth 10.
        let k = Matrix3::new(50.0, 0.0, 32.0, 0.0, 50.0, 24.0, 0.0, 0.0, 1.0);
        let camera = Camera::new(k, Matrix4::identity());
        let depth = Array2::from_elem((48, 64), 10.0f32);
        let mut confidence = Array2::from_elem((24, 32), 0.5f32);
        confidence[[0, 0]] = 1.0;
        let view = SupportView { camera: camera.clone(), depth, confidence: Some(confidence) };
        let on = camera.back_project(32.5, 24.5, 10.0);
        let corner = camera.back_project(0.5, 0.5, 10.0);
        let off = camera.back_project(32.5, 24.5, 11.0);
        let outside = [1000.0f32, 0.0, 10.0];
        let f = |p: Vector3<f64>| [p[0] as f32, p[1] as f32, p[2] as f32];
        let points = [f(on), f(corner), f(off), outside];
        let (conf, counts) = point_support(&points, &[view]);
        assert_eq!(conf, vec![128, 255, 0, 0]);
        assert_eq!(counts, vec![2]);
    }
}
