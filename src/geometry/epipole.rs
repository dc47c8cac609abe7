//! Epipoles of a (reference, source) pair at half resolution (spec section 2).
//!
//! The published code intersects epipolar lines and fails when the epipole is at infinity; here
//! the epipole is the projection of the other camera's centre, kept homogeneous so that case is an
//! ordinary value: the feature graph computes `u = x * w - ex`, `v = y * w - ey` and normalises, so
//! `w = 1` is the published formula and `w = 0` a constant (parallel) direction field.

use nalgebra::Vector3;

use crate::geometry::camera::Camera;

/// Below this `|w| / |(x, y)|` the epipole lies beyond 1e9 pixels and is treated as at infinity.
pub const INFINITY_RATIO: f64 = 1e-9;

/// A homogeneous epipole: `w = 1` with `(x, y)` in pixels, or `w = 0` with `(x, y)` a unit direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Epipole {
    /// Pixel x (finite) or direction x (at infinity).
    pub x: f64,
    /// Pixel y (finite) or direction y (at infinity).
    pub y: f64,
    /// 1 for a finite epipole, 0 at infinity.
    pub w: f64,
}

impl Epipole {
    /// Normalises a homogeneous point `(x, y, w)`. When all three vanish (coincident camera
    /// centres: no epipolar geometry) the result is the direction `(1, 0, 0)`.
    pub fn from_homogeneous(p: Vector3<f64>) -> Self {
        let xy = p.x.hypot(p.y);
        let finite = p.iter().all(|v| v.is_finite());
        if finite && p.z.abs() > INFINITY_RATIO * xy && p.z != 0.0 {
            Epipole { x: p.x / p.z, y: p.y / p.z, w: 1.0 }
        } else if finite && xy > 0.0 {
            Epipole { x: p.x / xy, y: p.y / xy, w: 0.0 }
        } else {
            Epipole { x: 1.0, y: 0.0, w: 0.0 }
        }
    }

    /// Whether the epipole is a point of the image plane (`w = 1`).
    pub fn is_finite(&self) -> bool {
        self.w != 0.0
    }

    /// The epipole for pixel coordinates scaled by `s` (a level `l` uses `s = 1 / 2^l`); a direction
    /// is unchanged.
    pub fn scaled(&self, s: f64) -> Self {
        if self.is_finite() {
            Epipole { x: self.x * s, y: self.y * s, w: 1.0 }
        } else {
            *self
        }
    }

    /// `[x, y, w]` as the f32 triple the feature graph takes.
    pub fn to_f32(&self) -> [f32; 3] {
        [self.x as f32, self.y as f32, self.w as f32]
    }
}

/// Projection of the world point `c` into `camera`, as an epipole.
pub fn project_point(camera: &Camera, c: &Vector3<f64>) -> Epipole {
    let pc = camera.rotation() * c + camera.translation();
    Epipole::from_homogeneous(camera.k * pc)
}

/// The two epipoles of a pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpipolePair {
    /// The source centre seen from the reference image.
    pub reference: Epipole,
    /// The reference centre seen from the source image.
    pub source: Epipole,
}

/// Epipoles at half resolution for cameras at the network input size (K rows 0 and 1 are halved).
pub fn half_res_epipoles(ref_cam: &Camera, src_cam: &Camera) -> EpipolePair {
    let r = ref_cam.scaled(0.5, 0.5);
    let s = src_cam.scaled(0.5, 0.5);
    EpipolePair {
        reference: project_point(&r, &src_cam.center()),
        source: project_point(&s, &ref_cam.center()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Matrix4};

    fn cam(t: [f64; 3]) -> Camera {
        let k = Matrix3::new(100.0, 0.0, 32.0, 0.0, 100.0, 24.0, 0.0, 0.0, 1.0);
        let mut e = Matrix4::identity();
        e[(0, 3)] = t[0];
        e[(1, 3)] = t[1];
        e[(2, 3)] = t[2];
        Camera::new(k, e)
    }

    #[test]
    fn sideways_translation_is_at_infinity() {
        let p = half_res_epipoles(&cam([0.0, 0.0, 0.0]), &cam([-3.0, 0.0, 0.0]));
        assert_eq!(p.reference.w, 0.0);
        assert!((p.reference.x.abs() - 1.0).abs() < 1e-12 && p.reference.y.abs() < 1e-12);
        assert_eq!(p.source.w, 0.0);
        assert!((p.source.x.hypot(p.source.y) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn forward_translation_is_the_principal_point() {
        let p = half_res_epipoles(&cam([0.0, 0.0, 0.0]), &cam([0.0, 0.0, -2.0]));
        assert_eq!(p.reference, Epipole { x: 16.0, y: 12.0, w: 1.0 });
        assert_eq!(p.reference.scaled(0.5), Epipole { x: 8.0, y: 6.0, w: 1.0 });
    }

    #[test]
    fn coincident_centres_do_not_fail() {
        let p = half_res_epipoles(&cam([0.0, 0.0, 0.0]), &cam([0.0, 0.0, 0.0]));
        assert_eq!(p.reference, Epipole { x: 1.0, y: 0.0, w: 0.0 });
    }
}
