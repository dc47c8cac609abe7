//! Per-view pinhole geometry precomputed for the inner loops of fusion and normal estimation.
//!
//! `Camera::back_project` inverts K on every call; fusion projects billions of points, so the
//! matrices are flattened once per view here. Pixel convention (the same as `Camera`): pixel
//! `(x, y)` of the depth map is the integer image point `(x, y)`, depth is `z` in the camera frame.

use crate::geometry::camera::Camera;

/// Flattened `K`, `[R | t]`, `R^T K^-1` and centre of one camera.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ViewGeometry {
    /// `R^T K^-1`, row-major: `X = C + d * ray * [x, y, 1]`.
    ray: [[f64; 3]; 3],
    /// Camera centre in world coordinates.
    pub center: [f64; 3],
    /// `K [R | t]`, 3x4 row-major.
    proj: [[f64; 4]; 3],
    /// Row 2 of `[R | t]` (depth of a world point).
    zrow: [f64; 4],
    /// Whether row 2 of K is `[0, 0, 1]` (then the homogeneous `w` of `proj` is the depth).
    standard_k: bool,
    /// Focal length in pixels along x (`K[0][0]`).
    pub fx: f64,
}

impl ViewGeometry {
    /// `None` when K is singular or an entry of K or the extrinsic is not finite.
    pub fn new(camera: &Camera) -> Option<Self> {
        if camera.k.iter().chain(camera.extrinsic.iter()).any(|v| !v.is_finite()) {
            return None;
        }
        let kinv = camera.k.try_inverse()?;
        if kinv.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let r = camera.rotation();
        let t = camera.translation();
        let ray_m = r.transpose() * kinv;
        let c = camera.center();
        let p = camera.k * r;
        let kt = camera.k * t;
        let mut ray = [[0.0; 3]; 3];
        let mut proj = [[0.0; 4]; 3];
        for i in 0..3 {
            for j in 0..3 {
                ray[i][j] = ray_m[(i, j)];
                proj[i][j] = p[(i, j)];
            }
            proj[i][3] = kt[i];
        }
        let zrow = [r[(2, 0)], r[(2, 1)], r[(2, 2)], t[2]];
        let standard_k = camera.k[(2, 0)] == 0.0 && camera.k[(2, 1)] == 0.0 && camera.k[(2, 2)] == 1.0;
        Some(Self { ray, center: [c.x, c.y, c.z], proj, zrow, standard_k, fx: camera.k[(0, 0)] })
    }

    /// World point seen at pixel `(x, y)` with depth `d`.
    #[inline(always)]
    pub fn back_project(&self, x: f64, y: f64, d: f64) -> [f64; 3] {
        let r = &self.ray;
        let c = &self.center;
        [
            c[0] + d * (r[0][0] * x + r[0][1] * y + r[0][2]),
            c[1] + d * (r[1][0] * x + r[1][1] * y + r[1][2]),
            c[2] + d * (r[2][0] * x + r[2][1] * y + r[2][2]),
        ]
    }

    /// World point to `(u, v, depth)`; `u, v` are meaningless when `depth <= 0`.
    #[inline(always)]
    pub fn project(&self, p: &[f64; 3]) -> (f64, f64, f64) {
        let m = &self.proj;
        let hx = m[0][0] * p[0] + m[0][1] * p[1] + m[0][2] * p[2] + m[0][3];
        let hy = m[1][0] * p[0] + m[1][1] * p[1] + m[1][2] * p[2] + m[1][3];
        let hw = m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2] + m[2][3];
        let depth = if self.standard_k { hw } else { self.depth_of(p) };
        let inv = 1.0 / hw;
        (hx * inv, hy * inv, depth)
    }

    /// Depth (z in the camera frame) of a world point.
    #[inline(always)]
    pub fn depth_of(&self, p: &[f64; 3]) -> f64 {
        let z = &self.zrow;
        z[0] * p[0] + z[1] * p[1] + z[2] * p[2] + z[3]
    }

    /// Row `axis` of `R^T K^-1`: `X[axis] = C[axis] + d * (row . [x, y, 1])`.
    pub fn ray_row(&self, axis: usize) -> [f64; 3] {
        self.ray[axis]
    }

    /// Distance between the two camera centres.
    pub fn baseline(&self, other: &ViewGeometry) -> f64 {
        let d = [
            self.center[0] - other.center[0],
            self.center[1] - other.center[1],
            self.center[2] - other.center[2],
        ];
        (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
    }
}

/// Nearest pixel of the image point `(u, v)` (round half up), `None` outside `width x height`.
#[inline(always)]
pub(crate) fn nearest_pixel(u: f64, v: f64, width: usize, height: usize) -> Option<(usize, usize)> {
    let x = u + 0.5;
    let y = v + 0.5;
    // Comparisons are false for NaN, which rejects it too; truncation is floor for x, y >= 0.
    if x >= 0.0 && y >= 0.0 && x < width as f64 && y < height as f64 {
        Some((x as usize, y as usize))
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Matrix4, Vector3};

    fn camera() -> Camera {
        let k = Matrix3::new(500.0, 0.0, 320.0, 0.0, 510.0, 240.0, 0.0, 0.0, 1.0);
        let r = nalgebra::Rotation3::from_euler_angles(0.1, -0.2, 0.3).into_inner();
        let mut e = Matrix4::identity();
        e.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        e.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::new(0.3, -0.1, 2.0));
        Camera::new(k, e)
    }

    #[test]
    fn matches_camera_methods() {
        let cam = camera();
        let g = ViewGeometry::new(&cam).unwrap();
        let p = g.back_project(100.0, 50.0, 3.5);
        let q = cam.back_project(100.0, 50.0, 3.5);
        for i in 0..3 {
            assert!((p[i] - q[i]).abs() < 1e-12);
        }
        let (u, v, d) = g.project(&p);
        let (u2, v2, d2) = cam.project(&q);
        assert!((u - u2).abs() < 1e-9 && (v - v2).abs() < 1e-9 && (d - d2).abs() < 1e-12);
        assert!((u - 100.0).abs() < 1e-9 && (v - 50.0).abs() < 1e-9 && (d - 3.5).abs() < 1e-12);
        assert!((g.depth_of(&p) - 3.5).abs() < 1e-12);
    }

    #[test]
    fn nearest_pixel_bounds() {
        assert_eq!(nearest_pixel(-0.5, 0.0, 4, 3), Some((0, 0)));
        assert_eq!(nearest_pixel(-0.51, 0.0, 4, 3), None);
        assert_eq!(nearest_pixel(3.49, 2.49, 4, 3), Some((3, 2)));
        assert_eq!(nearest_pixel(3.5, 0.0, 4, 3), None);
        assert_eq!(nearest_pixel(f64::NAN, 0.0, 4, 3), None);
    }

    #[test]
    fn singular_k_rejected() {
        let mut cam = camera();
        cam.k = Matrix3::zeros();
        assert!(ViewGeometry::new(&cam).is_none());
    }
}
