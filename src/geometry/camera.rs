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

/// Largest `|R^T R - I|` (entry-wise) taken as the rounding of a file's printed digits: the
/// rotation is used as it is.
pub const ROTATION_ROUNDING: f64 = 1e-3;
/// Largest `|R^T R - I|` still repaired (with a warning) by taking the nearest rotation; anything
/// further off, or a reflection (`det R < 0`), is not a rotation and is refused.
pub const ROTATION_REPAIRABLE: f64 = 0.05;

/// What [`check_camera`] did to a camera it accepted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CameraCheck {
    /// The camera is valid as it is.
    Valid,
    /// The rotation was off by `error` (`|R^T R - I|`) and was replaced by the nearest rotation.
    Orthonormalised { error: f64 },
}

/// Checks a camera before any work uses it: every entry of K and of the extrinsic finite, positive
/// focal lengths, an invertible K, and a rotation block that is a rotation (`det R = +1` and
/// `R^T R = I` within [`ROTATION_ROUNDING`]). A rotation off by more, up to [`ROTATION_REPAIRABLE`],
/// is replaced by the nearest rotation (`U V^T` of its SVD); one further off, singular or a
/// reflection is refused. The error says what is wrong, for the caller to prefix with the file.
pub fn check_camera(camera: &mut Camera) -> std::result::Result<CameraCheck, String> {
    if let Some(v) = camera.k.iter().find(|v| !v.is_finite()) {
        return Err(format!("the intrinsic matrix holds {v}; every entry must be a finite number"));
    }
    if let Some(v) = camera.extrinsic.iter().find(|v| !v.is_finite()) {
        return Err(format!("the extrinsic matrix holds {v}; every entry must be a finite number"));
    }
    let (fx, fy) = (camera.k[(0, 0)], camera.k[(1, 1)]);
    if !(fx > 0.0 && fy > 0.0) {
        return Err(format!("the focal lengths are fx = {fx}, fy = {fy}; both must be positive (pixels)"));
    }
    if camera.k.try_inverse().is_none() {
        return Err("the intrinsic matrix is singular; check the calibration".into());
    }
    let r = camera.rotation();
    let det = r.determinant();
    let error = (r.transpose() * r - Matrix3::identity()).abs().max();
    if det <= 0.0 || error > ROTATION_REPAIRABLE {
        return Err(format!(
            "the extrinsic rotation is not a rotation (det {det:.4}, |R^T R - I| = {error:.2e}); a world-to-camera \
             matrix needs an orthonormal rotation with det +1"
        ));
    }
    if error <= ROTATION_ROUNDING {
        return Ok(CameraCheck::Valid);
    }
    let svd = r.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err("the extrinsic rotation could not be decomposed (SVD failed)".into());
    };
    let nearest = u * v_t;
    if nearest.determinant() <= 0.0 {
        return Err(format!("the extrinsic rotation is not a rotation (det {det:.4})"));
    }
    camera.extrinsic.fixed_view_mut::<3, 3>(0, 0).copy_from(&nearest);
    Ok(CameraCheck::Orthonormalised { error })
}

/// Focal lengths beyond this many times the image's long side are no lens (a field of view under
/// 0.0006 degrees); the products of the warping overflow long before f64 does.
pub const MAX_FOCAL_PER_SIDE: f64 = 1e5;
/// Focal lengths under this fraction of the long side are no pinhole lens either (a field of view
/// past 179.98 degrees).
pub const MIN_FOCAL_PER_SIDE: f64 = 1e-4;
/// A camera farther than this from the origin (in the scene's units) leaves f64 no digits for the
/// scene's detail.
pub const MAX_CAMERA_DISTANCE: f64 = 1e15;

/// Checks a camera against the image it calibrates (`width x height` pixels), beyond
/// [`check_camera`]: a non-empty image, focal lengths that are a lens's for that size, a principal
/// point near the image, a skew below the focal length and a position f64 can hold. The error says
/// what is wrong, for the caller to prefix with the view.
pub fn check_camera_for_image(camera: &Camera, width: u32, height: u32) -> std::result::Result<(), String> {
    if width == 0 || height == 0 {
        return Err(format!("the image is {width}x{height} pixels; a view needs an image with pixels"));
    }
    if let Some(v) = camera.k.iter().chain(camera.extrinsic.iter()).find(|v| !v.is_finite()) {
        return Err(format!("the camera holds {v}; every entry must be a finite number"));
    }
    let side = f64::from(width.max(height));
    let (fx, fy) = (camera.k[(0, 0)], camera.k[(1, 1)]);
    for (name, f) in [("fx", fx), ("fy", fy)] {
        if !(f >= MIN_FOCAL_PER_SIDE * side && f <= MAX_FOCAL_PER_SIDE * side) {
            return Err(format!(
                "the focal length {name} = {f:e} pixels is no lens's for a {width}x{height} image (accepted: \
                 {:e} to {:e}, {MIN_FOCAL_PER_SIDE:e} to {MAX_FOCAL_PER_SIDE:e} times its long side); check the \
                 calibration's units (pixels) and the image it belongs to",
                MIN_FOCAL_PER_SIDE * side,
                MAX_FOCAL_PER_SIDE * side
            ));
        }
    }
    let (cx, cy) = (camera.k[(0, 2)], camera.k[(1, 2)]);
    let (w, h) = (f64::from(width), f64::from(height));
    if cx.abs() > 100.0 * w || cy.abs() > 100.0 * h {
        return Err(format!(
            "the principal point ({cx:e}, {cy:e}) lies more than 100 image sizes from a {width}x{height} image; check \
             the calibration's units (pixels)"
        ));
    }
    let skew = camera.k[(0, 1)];
    if skew.abs() > fx.abs() {
        return Err(format!("the skew {skew:e} exceeds the focal length {fx:e}; check the calibration"));
    }
    let bottom = [camera.k[(2, 0)], camera.k[(2, 1)], camera.k[(2, 2)]];
    if bottom != [0.0, 0.0, 1.0] {
        return Err(format!("the intrinsic matrix's last row is {bottom:?}, not [0, 0, 1]"));
    }
    let distance = camera.center().norm();
    if distance.is_nan() || distance > MAX_CAMERA_DISTANCE {
        return Err(format!(
            "the camera is {distance:e} units from the origin (at most {MAX_CAMERA_DISTANCE:e}), where f64 keeps no \
             digit of the scene's detail; check the extrinsic's translation"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cameras_that_are_no_lens_for_their_image_are_refused() {
        let c = cam();
        check_camera_for_image(&c, 640, 480).unwrap();
        assert!(check_camera_for_image(&c, 0, 480).unwrap_err().contains("0x480"));
        let mut big = c.clone();
        big.k[(0, 0)] = 1e300;
        assert!(check_camera_for_image(&big, 640, 480).unwrap_err().contains("fx = 1e300"));
        let mut tiny = c.clone();
        tiny.k[(1, 1)] = 1e-9;
        assert!(check_camera_for_image(&tiny, 640, 480).unwrap_err().contains("fy"));
        let mut far = c.clone();
        far.extrinsic[(0, 3)] = 1e300;
        assert!(check_camera_for_image(&far, 640, 480).unwrap_err().contains("from the origin"));
        let mut pp = c.clone();
        pp.k[(0, 2)] = 1e9;
        assert!(check_camera_for_image(&pp, 640, 480).unwrap_err().contains("principal point"));
        let mut nan = c;
        nan.k[(0, 1)] = f64::NAN;
        assert!(check_camera_for_image(&nan, 640, 480).unwrap_err().contains("NaN"));
    }

    fn cam() -> Camera {
        let k = Matrix3::new(500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0);
        let r = nalgebra::Rotation3::from_euler_angles(0.1, -0.2, 0.3);
        let mut e = Matrix4::identity();
        e.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        e[(0, 3)] = 1.0;
        Camera::new(k, e)
    }

    #[test]
    fn valid_camera_is_kept_as_it_is() {
        let mut c = cam();
        let before = c.clone();
        assert_eq!(check_camera(&mut c), Ok(CameraCheck::Valid));
        assert_eq!(c, before);
    }

    #[test]
    fn bad_intrinsics_and_extrinsics_are_refused() {
        for (r, c, v, want) in [
            (0, 0, f64::NAN, "NaN"),
            (1, 1, f64::INFINITY, "inf"),
            (0, 0, -500.0, "fx = -500"),
            (1, 1, 0.0, "fy = 0"),
        ] {
            let mut k = cam();
            k.k[(r, c)] = v;
            let e = check_camera(&mut k).unwrap_err();
            assert!(e.contains(want), "{e}");
        }
        let mut t = cam();
        t.extrinsic[(2, 3)] = f64::NAN;
        assert!(check_camera(&mut t).unwrap_err().contains("extrinsic matrix holds NaN"));
        // Singular (a zero row) and a reflection.
        let mut s = cam();
        for c in 0..3 {
            s.extrinsic[(1, c)] = 0.0;
        }
        assert!(check_camera(&mut s).unwrap_err().contains("not a rotation"));
        let mut m = cam();
        for c in 0..3 {
            m.extrinsic[(2, c)] = -m.extrinsic[(2, c)];
        }
        assert!(check_camera(&mut m).unwrap_err().contains("det -1"));
    }

    #[test]
    fn small_rotation_errors_are_repaired() {
        let mut c = cam();
        c.extrinsic[(0, 0)] += 0.01;
        let CameraCheck::Orthonormalised { error } = check_camera(&mut c).unwrap() else {
            panic!("not repaired")
        };
        assert!(error > 0.005 && error < 0.05, "{error}");
        let r = c.rotation();
        assert!((r.transpose() * r - Matrix3::identity()).abs().max() < 1e-12);
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        assert!((r - cam().rotation()).abs().max() < 0.01);
        // The translation is left alone.
        assert_eq!(c.translation(), cam().translation());
    }
}
