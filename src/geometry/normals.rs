//! Surface normals estimated from a depth map.
//!
//! For pixel `p` with depth `d`, `X = back_project(p, d)`. Horizontally the right neighbour is used,
//! the left one when the right is missing (outside the image or without depth) or when the left one
//! is closer in depth (so that a depth edge on one side does not tilt the normal); vertically the
//! same with down and up. `n = (X_h - X) x (X_v - X)`, normalised and flipped, when needed, to face
//! the camera (`n . (C - X) > 0`). Normals are in the world frame. A pixel without depth or without
//! a horizontal or vertical neighbour gets the zero vector.

use ndarray::{Array2, Array3};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::fusion::geometry::ViewGeometry;
use crate::geometry::camera::Camera;

/// World-frame normals `[H, W, 3]` of a depth map `[H, W]` (depth `<= 0` or not finite: no depth).
pub fn estimate_normals(camera: &Camera, depth: &Array2<f32>) -> Result<Array3<f32>> {
    let geom = ViewGeometry::new(camera).ok_or_else(|| {
        Error::Fusion("normal estimation: camera intrinsics are singular or not finite".into())
    })?;
    let (h, w) = depth.dim();
    let std = depth.as_standard_layout();
    let slice = std
        .as_slice()
        .ok_or_else(|| Error::Fusion("normal estimation: depth map is not contiguous".into()))?;
    let data = normals_from_slice(&geom, slice, w, h)?;
    Array3::from_shape_vec((h, w, 3), data).map_err(|e| Error::Fusion(format!("normal estimation: {e}")))
}

/// Rotate world-frame normals `[H, W, 3]` into the camera frame (`n_cam = R n_world`), the frame of
/// COLMAP's normal maps.
pub fn to_camera_frame(camera: &Camera, normals: &Array3<f32>) -> Array3<f32> {
    let r = camera.rotation();
    let mut out = normals.clone();
    out.outer_iter_mut().into_par_iter().for_each(|mut row| {
        for mut n in row.outer_iter_mut() {
            let v = nalgebra::Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
            let c = r * v;
            n[0] = c.x as f32;
            n[1] = c.y as f32;
            n[2] = c.z as f32;
        }
    });
    out
}

#[inline(always)]
fn valid(d: f32) -> bool {
    d > 0.0 && d.is_finite()
}

/// Row-major `[h * w * 3]` normals of a row-major `[h * w]` depth slice (rows in parallel). The
/// output is allocated fallibly: [`Error::OutOfMemory`] naming it when the system refuses.
pub(crate) fn normals_from_slice(geom: &ViewGeometry, depth: &[f32], w: usize, h: usize) -> Result<Vec<f32>> {
    let mut out = crate::limits::try_filled(w.saturating_mul(h).saturating_mul(3), 0.0f32, || {
        format!("the normals of a {w}x{h} depth map")
    })?;
    if w == 0 || h == 0 {
        return Ok(out);
    }
    out.par_chunks_mut(w * 3).enumerate().for_each(|(y, row)| {
        for x in 0..w {
            let n = normal_at(geom, depth, w, h, x, y);
            row[x * 3..x * 3 + 3].copy_from_slice(&n);
        }
    });
    Ok(out)
}

/// Pick the neighbour offset (`+1` first, `-1` as the fallback or when closer in depth).
#[inline(always)]
fn pick(d: f32, plus: Option<f32>, minus: Option<f32>) -> Option<(i64, f32)> {
    let plus = plus.filter(|&v| valid(v));
    let minus = minus.filter(|&v| valid(v));
    match (plus, minus) {
        (Some(p), Some(m)) => {
            if (m - d).abs() < (p - d).abs() {
                Some((-1, m))
            } else {
                Some((1, p))
            }
        }
        (Some(p), None) => Some((1, p)),
        (None, Some(m)) => Some((-1, m)),
        (None, None) => None,
    }
}

/// Normal of pixel `(x, y)`; zero when it cannot be estimated.
#[inline]
pub(crate) fn normal_at(
    geom: &ViewGeometry,
    depth: &[f32],
    w: usize,
    h: usize,
    x: usize,
    y: usize,
) -> [f32; 3] {
    let i = y * w + x;
    let d = depth[i];
    if !valid(d) {
        return [0.0; 3];
    }
    let right = (x + 1 < w).then(|| depth[i + 1]);
    let left = (x > 0).then(|| depth[i - 1]);
    let down = (y + 1 < h).then(|| depth[i + w]);
    let up = (y > 0).then(|| depth[i - w]);
    let (Some((dx, dh)), Some((dy, dv))) = (pick(d, right, left), pick(d, down, up)) else {
        return [0.0; 3];
    };
    let (xf, yf) = (x as f64, y as f64);
    let p = geom.back_project(xf, yf, d as f64);
    let ph = geom.back_project(xf + dx as f64, yf, dh as f64);
    let pv = geom.back_project(xf, yf + dy as f64, dv as f64);
    let a = [ph[0] - p[0], ph[1] - p[1], ph[2] - p[2]];
    let b = [pv[0] - p[0], pv[1] - p[1], pv[2] - p[2]];
    let mut n = [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    if !(len > 0.0 && len.is_finite()) {
        return [0.0; 3];
    }
    let c = geom.center;
    let to_cam = [c[0] - p[0], c[1] - p[1], c[2] - p[2]];
    let s = if n[0] * to_cam[0] + n[1] * to_cam[1] + n[2] * to_cam[2] < 0.0 { -1.0 / len } else { 1.0 / len };
    for v in &mut n {
        *v *= s;
    }
    [n[0] as f32, n[1] as f32, n[2] as f32]
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Matrix4, Vector3};

    fn camera() -> Camera {
        Camera::new(Matrix3::new(50.0, 0.0, 16.0, 0.0, 50.0, 12.0, 0.0, 0.0, 1.0), Matrix4::identity())
    }

    /// Depth of the plane `n . X = c` seen by the identity camera.
    fn plane_depth(cam: &Camera, w: usize, h: usize, n: Vector3<f64>, c: f64) -> Array2<f32> {
        let kinv = cam.k.try_inverse().unwrap();
        Array2::from_shape_fn((h, w), |(y, x)| {
            let ray = kinv * Vector3::new(x as f64, y as f64, 1.0);
            (c / n.dot(&ray)) as f32
        })
    }

    #[test]
    fn slanted_plane_normals_exact_and_facing_camera() {
        let cam = camera();
        let n = Vector3::new(0.3, -0.2, -1.0).normalize();
        let depth = plane_depth(&cam, 32, 24, n, -4.0);
        let normals = estimate_normals(&cam, &depth).unwrap();
        for y in 0..24 {
            for x in 0..32 {
                let m = Vector3::new(
                    normals[[y, x, 0]] as f64,
                    normals[[y, x, 1]] as f64,
                    normals[[y, x, 2]] as f64,
                );
                assert!((m - n).norm() < 1e-4, "({x},{y}) {m:?} vs {n:?}");
            }
        }
    }

    #[test]
    fn edges_and_holes() {
        let cam = camera();
        let mut depth = Array2::from_elem((4, 5), 2.0f32);
        depth[[1, 1]] = 0.0;
        // A pixel whose right and down neighbours are missing falls back to left and up.
        depth[[2, 3]] = 2.0;
        depth[[2, 4]] = 0.0;
        depth[[3, 3]] = f32::NAN;
        let normals = estimate_normals(&cam, &depth).unwrap();
        assert_eq!(normals[[1, 1, 0]], 0.0);
        assert_eq!(normals[[1, 1, 2]], 0.0);
        let z = normals[[2, 3, 2]];
        assert!((z + 1.0).abs() < 1e-6, "fronto-parallel plane faces the camera: {z}");
        // Isolated pixel: no neighbours at all.
        let mut iso = Array2::zeros((3, 3));
        iso[[1, 1]] = 1.0f32;
        let n = estimate_normals(&cam, &iso).unwrap();
        assert_eq!([n[[1, 1, 0]], n[[1, 1, 1]], n[[1, 1, 2]]], [0.0, 0.0, 0.0]);
    }

    #[test]
    fn camera_frame_rotation() {
        let mut cam = camera();
        let r = nalgebra::Rotation3::from_euler_angles(0.0, 0.5, 0.0).into_inner();
        cam.extrinsic.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        let mut nw = Array3::zeros((1, 1, 3));
        nw[[0, 0, 2]] = 1.0f32;
        let nc = to_camera_frame(&cam, &nw);
        let expect = r * Vector3::new(0.0, 0.0, 1.0);
        assert!((nc[[0, 0, 0]] as f64 - expect.x).abs() < 1e-6);
        assert!((nc[[0, 0, 2]] as f64 - expect.z).abs() < 1e-6);
    }
}
