//! COLMAP's lens models: the map from a camera-frame direction to a pixel, and its inverse.
//!
//! A model maps the normalised image point `(u, v) = (X/Z, Y/Z)` of a camera-frame point to the
//! pixel `(fx * xd + cx, fy * yd + cy)`, where `(xd, yd)` is the distorted point. COLMAP's pixel
//! convention: `(0, 0)` is the top-left corner of the top-left pixel, whose centre is `(0.5, 0.5)`.
//!
//! * Perspective models (`SIMPLE_RADIAL`, `RADIAL`, `OPENCV`, `FULL_OPENCV`) distort `(u, v)` itself.
//! * Fisheye models first take the point to its equidistant position `w = atan(r) / r * (u, v)`
//!   (`r = |(u, v)|`, so `|w|` is the angle from the optical axis), then distort `w` by a polynomial
//!   in `|w|` (`OPENCV_FISHEYE`, `SIMPLE_RADIAL_FISHEYE`, `RADIAL_FISHEYE`) or by the OpenCV-style
//!   radial, tangential and thin-prism terms (`THIN_PRISM_FISHEYE`).
//!
//! The inverse solves `distort(w) = p` by Newton's method from `w = p`, as COLMAP's undistortion
//! does by iteration; fisheye models solve in the equidistant space (well conditioned up to 90
//! degrees) and map back by `tan`.

use super::CameraModel;

/// The distortion of one camera: its model and the parameters after the focal lengths and
/// principal point, in COLMAP's order.
#[derive(Debug, Clone, PartialEq)]
pub struct Distortion {
    pub model: CameraModel,
    pub params: Vec<f64>,
}

/// Steps of Newton's method before the inverse gives up.
const MAX_ITERATIONS: usize = 100;
/// A step below this ends the iteration (normalised units: 1e-12 of the focal length).
const STEP_TOLERANCE: f64 = 1e-12;
/// Largest residual accepted for a solution (a point outside the model's invertible domain).
const RESIDUAL_TOLERANCE: f64 = 1e-9;

impl Distortion {
    /// The models this module undistorts.
    pub fn supports(model: CameraModel) -> bool {
        use CameraModel::*;
        matches!(
            model,
            SimplePinhole
                | Pinhole
                | SimpleRadial
                | Radial
                | OpenCv
                | FullOpenCv
                | OpenCvFisheye
                | SimpleRadialFisheye
                | RadialFisheye
                | ThinPrismFisheye
        )
    }

    /// Number of distortion parameters of `model` (those after focal lengths and principal point).
    pub fn num_params(model: CameraModel) -> usize {
        model.num_params() - model.first_distortion()
    }

    /// True when the model distorts nothing: a pinhole model, or a perspective one with all
    /// distortion parameters zero (fisheye models bend rays even then).
    pub fn is_identity(&self) -> bool {
        !self.model.is_fisheye() && self.params.iter().all(|&p| p == 0.0)
    }

    /// The distorted normalised point of the undistorted normalised point `(u, v)`.
    pub fn distort(&self, u: f64, v: f64) -> (f64, f64) {
        let (a, b) = if self.model.is_fisheye() { to_equidistant(u, v) } else { (u, v) };
        let (da, db) = self.delta(a, b);
        (a + da, b + db)
    }

    /// The undistorted normalised point whose distortion is `(x, y)`, or `None` when the iteration
    /// finds none (a point outside the region the model maps one to one, or non-finite input).
    pub fn undistort(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        if !(x.is_finite() && y.is_finite()) {
            return None;
        }
        let (a, b) = self.invert_delta(x, y)?;
        if self.model.is_fisheye() {
            from_equidistant(a, b)
        } else {
            Some((a, b))
        }
    }

    /// The distortion offset of the model at `(a, b)` (the equidistant point for fisheye models).
    fn delta(&self, a: f64, b: f64) -> (f64, f64) {
        use CameraModel::*;
        let p = &self.params;
        let k = |i: usize| p.get(i).copied().unwrap_or(0.0);
        let (a2, b2, ab) = (a * a, b * b, a * b);
        let r2 = a2 + b2;
        let tangential =
            |p1: f64, p2: f64| (2.0 * p1 * ab + p2 * (r2 + 2.0 * a2), 2.0 * p2 * ab + p1 * (r2 + 2.0 * b2));
        match self.model {
            SimplePinhole | Pinhole => (0.0, 0.0),
            SimpleRadial | SimpleRadialFisheye => {
                let radial = k(0) * r2;
                (a * radial, b * radial)
            }
            Radial | RadialFisheye => {
                let radial = k(0) * r2 + k(1) * r2 * r2;
                (a * radial, b * radial)
            }
            OpenCv => {
                let radial = k(0) * r2 + k(1) * r2 * r2;
                let (ta, tb) = tangential(k(2), k(3));
                (a * radial + ta, b * radial + tb)
            }
            FullOpenCv => {
                let (r4, r6) = (r2 * r2, r2 * r2 * r2);
                let radial =
                    (1.0 + k(0) * r2 + k(1) * r4 + k(4) * r6) / (1.0 + k(5) * r2 + k(6) * r4 + k(7) * r6);
                let (ta, tb) = tangential(k(2), k(3));
                (a * radial - a + ta, b * radial - b + tb)
            }
            OpenCvFisheye => {
                let (r4, r6, r8) = (r2 * r2, r2 * r2 * r2, r2 * r2 * r2 * r2);
                let radial = k(0) * r2 + k(1) * r4 + k(2) * r6 + k(3) * r8;
                (a * radial, b * radial)
            }
            ThinPrismFisheye => {
                let (r4, r6, r8) = (r2 * r2, r2 * r2 * r2, r2 * r2 * r2 * r2);
                let radial = k(0) * r2 + k(1) * r4 + k(4) * r6 + k(5) * r8;
                let (ta, tb) = tangential(k(2), k(3));
                (a * radial + ta + k(6) * r2, b * radial + tb + k(7) * r2)
            }
            // Not undistorted here (refused before a Distortion is made).
            Fov | RadTanThinPrismFisheye => (0.0, 0.0),
        }
    }

    /// The Jacobian determinant of `w -> w + delta(w)` at `(a, b)` (central differences).
    fn jacobian(&self, a: f64, b: f64) -> [f64; 4] {
        let h = 1e-7 * (1.0 + a.abs().max(b.abs()));
        let (pa, pb) = self.delta(a + h, b);
        let (ma, mb) = self.delta(a - h, b);
        let (qa, qb) = self.delta(a, b + h);
        let (na, nb) = self.delta(a, b - h);
        [
            1.0 + (pa - ma) / (2.0 * h),
            (qa - na) / (2.0 * h),
            (pb - mb) / (2.0 * h),
            1.0 + (qb - nb) / (2.0 * h),
        ]
    }

    /// Solves `w + delta(w) = (x, y)` by Newton's method. A solution where the map folds over
    /// (past the radius where barrel distortion turns back) is no solution: the lens does not
    /// image such a point there.
    fn invert_delta(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        let (mut a, mut b) = (x, y);
        for _ in 0..MAX_ITERATIONS {
            let (da, db) = self.delta(a, b);
            let (fa, fb) = (a + da - x, b + db - y);
            let [j00, j01, j10, j11] = self.jacobian(a, b);
            let det = j00 * j11 - j01 * j10;
            if !(det.is_finite() && det.abs() > 1e-300) {
                return None;
            }
            let sa = (j11 * fa - j01 * fb) / det;
            let sb = (-j10 * fa + j00 * fb) / det;
            a -= sa;
            b -= sb;
            if !(a.is_finite() && b.is_finite()) {
                return None;
            }
            if sa.abs().max(sb.abs()) < STEP_TOLERANCE * (1.0 + a.abs().max(b.abs())) {
                break;
            }
        }
        let (da, db) = self.delta(a, b);
        let residual = (a + da - x).abs().max((b + db - y).abs());
        let [j00, j01, j10, j11] = self.jacobian(a, b);
        // Folded: the map reverses orientation there, or turned the point back through the centre
        // (both axes reversed, as barrel distortion does far out).
        let unfolded = j00 * j11 - j01 * j10 > 0.0 && a * x + b * y >= 0.0;
        (unfolded && residual <= RESIDUAL_TOLERANCE * (1.0 + x.abs().max(y.abs()))).then_some((a, b))
    }
}

/// `atan(r) / r * (u, v)`: the point at the same azimuth whose norm is the ray's angle.
fn to_equidistant(u: f64, v: f64) -> (f64, f64) {
    let r = u.hypot(v);
    if r > f64::EPSILON {
        let s = r.atan() / r;
        (u * s, v * s)
    } else {
        (u, v)
    }
}

/// The inverse of [`to_equidistant`]; `None` at or past 90 degrees (no point in front of the camera).
fn from_equidistant(a: f64, b: f64) -> Option<(f64, f64)> {
    let theta = a.hypot(b);
    if theta >= std::f64::consts::FRAC_PI_2 {
        return None;
    }
    if theta > f64::EPSILON {
        let s = theta.tan() / theta;
        Some((a * s, b * s))
    } else {
        Some((a, b))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn examples() -> Vec<Distortion> {
        use CameraModel::*;
        let d = |model, params: &[f64]| Distortion { model, params: params.to_vec() };
        vec![
            d(SimplePinhole, &[]),
            d(Pinhole, &[]),
            d(SimpleRadial, &[-0.12]),
            d(Radial, &[-0.1, 0.02]),
            d(OpenCv, &[-0.08, 0.01, 0.001, -0.002]),
            d(FullOpenCv, &[-0.08, 0.01, 0.001, -0.002, 0.001, 0.01, 0.002, 0.001]),
            d(OpenCvFisheye, &[0.05, -0.01, 0.002, 0.0005]),
            d(SimpleRadialFisheye, &[0.05]),
            d(RadialFisheye, &[0.05, -0.01]),
            d(ThinPrismFisheye, &[0.05, -0.01, 0.001, -0.001, 0.002, 0.0005, 0.001, -0.001]),
        ]
    }

    #[test]
    fn distort_of_undistort_is_the_identity_for_every_model() {
        for d in examples() {
            assert_eq!(d.params.len(), Distortion::num_params(d.model), "{:?}", d.model);
            assert!(Distortion::supports(d.model));
            let mut worst: f64 = 0.0;
            // Normalised points over a 66 x 51 degree field of view (and its centre exactly).
            for i in -20..=20 {
                for j in -15..=15 {
                    let (x, y) = (f64::from(i) * 0.032, f64::from(j) * 0.032);
                    let (u, v) = d.undistort(x, y).unwrap_or_else(|| panic!("{:?} at {x},{y}", d.model));
                    let (x2, y2) = d.distort(u, v);
                    worst = worst.max((x2 - x).abs().max((y2 - y).abs()));
                    // And the other way round.
                    let (xd, yd) = d.distort(x, y);
                    let (u2, v2) = d.undistort(xd, yd).unwrap();
                    worst = worst.max((u2 - x).abs().max((v2 - y).abs()));
                }
            }
            assert!(worst < 1e-10, "{:?}: round trip off by {worst:e}", d.model);
        }
    }

    #[test]
    fn the_models_distort_as_their_formulas_say() {
        // Radial: a point at r = 0.5 with k = -0.12 moves to r (1 - 0.12 r^2).
        let d = Distortion { model: CameraModel::SimpleRadial, params: vec![-0.12] };
        let (x, y) = d.distort(0.3, 0.4);
        assert!((x - 0.3 * 0.97).abs() < 1e-15 && (y - 0.4 * 0.97).abs() < 1e-15);
        // An ideal equidistant fisheye puts the ray at 45 degrees at radius pi / 4.
        let f = Distortion { model: CameraModel::SimpleRadialFisheye, params: vec![0.0] };
        assert!(!f.is_identity());
        let (x, y) = f.distort(1.0, 0.0);
        assert!((x - std::f64::consts::FRAC_PI_4).abs() < 1e-15 && y == 0.0);
        // Tangential terms: OPENCV's p1 moves a point on the y axis along y by p1 (r^2 + 2 y^2).
        let o = Distortion { model: CameraModel::OpenCv, params: vec![0.0, 0.0, 0.01, 0.0] };
        let (x, y) = o.distort(0.0, 0.5);
        assert!(x.abs() < 1e-15 && (y - (0.5 + 0.01 * 0.75)).abs() < 1e-15);
        assert!(Distortion { model: CameraModel::OpenCv, params: vec![0.0; 4] }.is_identity());
    }

    #[test]
    fn points_the_model_cannot_reach_have_no_inverse() {
        // Strong barrel distortion folds over past r = 1 / sqrt(3 |k|): no undistorted point
        // maps beyond its maximum, r (1 + k r^2) at that radius.
        let d = Distortion { model: CameraModel::SimpleRadial, params: vec![-0.5] };
        assert!(d.undistort(2.0, 0.0).is_none());
        assert!(d.undistort(f64::NAN, 0.0).is_none());
        // A fisheye point beyond 90 degrees.
        let f = Distortion { model: CameraModel::SimpleRadialFisheye, params: vec![0.0] };
        assert!(f.undistort(2.0, 0.0).is_none());
        assert!(f.undistort(1.5, 0.0).is_some());
    }
}
