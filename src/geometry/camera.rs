//! Pinhole cameras: intrinsics, world-to-camera extrinsics and the depth range a view is searched over.

use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};

/// Depth range of a view as read from its camera file (before `interval_scale`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthRange {
    /// Nearest depth searched.
    pub min: f64,
    /// Spacing of the base hypotheses.
    pub interval: f64,
    /// Farthest depth, when the file gave one.
    pub max: Option<f64>,
    /// Number of base hypotheses, when the file gave one.
    pub num: Option<u32>,
}

/// A calibrated pinhole camera. `extrinsic` maps world points to camera coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub k: Matrix3<f64>,
    pub extrinsic: Matrix4<f64>,
}

impl Camera {
    pub fn new(k: Matrix3<f64>, extrinsic: Matrix4<f64>) -> Self {
        Self { k, extrinsic }
    }

    pub fn rotation(&self) -> Matrix3<f64> {
        self.extrinsic.fixed_view::<3, 3>(0, 0).into_owned()
    }

    pub fn translation(&self) -> Vector3<f64> {
        self.extrinsic.fixed_view::<3, 1>(0, 3).into_owned()
    }

    /// Camera centre in world coordinates: `-R^T t`.
    pub fn center(&self) -> Vector3<f64> {
        -(self.rotation().transpose() * self.translation())
    }

    /// The same camera with rows 0 and 1 of K scaled (an image resized by `sx` x `sy`).
    pub fn scaled(&self, sx: f64, sy: f64) -> Self {
        let mut k = self.k;
        for c in 0..3 {
            k[(0, c)] *= sx;
            k[(1, c)] *= sy;
        }
        Self { k, extrinsic: self.extrinsic }
    }

    /// 4x4 projection `[[K, 0], [0, 1]] @ E`.
    pub fn projection(&self) -> Matrix4<f64> {
        let mut kk = Matrix4::identity();
        kk.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.k);
        kk * self.extrinsic
    }

    /// World point to pixel coordinates and depth (z in the camera frame).
    pub fn project(&self, x: &Vector3<f64>) -> (f64, f64, f64) {
        let pc = self.extrinsic * Vector4::new(x.x, x.y, x.z, 1.0);
        let p = self.k * Vector3::new(pc.x, pc.y, pc.z);
        (p.x / p.z, p.y / p.z, pc.z)
    }

    /// Pixel (x, y) at depth `d` back to world coordinates.
    pub fn back_project(&self, x: f64, y: f64, d: f64) -> Vector3<f64> {
        let kinv = self.k.try_inverse().unwrap_or_else(Matrix3::identity);
        let pc = kinv * Vector3::new(x * d, y * d, d);
        self.rotation().transpose() * (pc - self.translation())
    }
}
