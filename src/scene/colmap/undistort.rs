//! Distorted COLMAP cameras as ideal pinhole views, the way `colmap image_undistorter` (3.8, its
//! defaults) makes them: the output camera keeps the focal lengths, and its size and principal
//! point are scaled so that the undistorted image just has no blank pixels; the image is resampled
//! bilinearly (masks: nearest neighbour).
//!
//! The size rule (COLMAP's `blank_pixels = 0`, `min_scale = 0.2`, `max_scale = 2`, whole image):
//! the pixel centres along the four borders of the distorted image are undistorted into the pinhole
//! camera `(fx, fy, cx, cy)` of the same size. Per axis, the scale that leaves no blank pixel is
//! `s = 1 / max(cx / (cx - inner_left), (W - 0.5 - cx) / (inner_right - cx))` (`inner_*`: the
//! border point nearest the centre; the same with `cy`, `H` for y), blended with the scale that
//! keeps every pixel (outer border points) by `blank_pixels`, and clipped to `[min_scale,
//! max_scale]`. The output is `floor(s W) x floor(s H)` (at least 1), with `(cx, cy)` scaled by the
//! new over the old size.

use ndarray::{Array2, Array3};
use rayon::prelude::*;

use super::distortion::Distortion;
use super::{CameraModel, ColmapCamera};

/// A camera with lens distortion, at the size of its images.
#[derive(Debug, Clone, PartialEq)]
pub struct LensCamera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: Distortion,
}

/// An ideal pinhole camera (COLMAP's `PINHOLE`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl PinholeCamera {
    /// `K` as COLMAP stores it (no half-pixel shift; see [`super`]).
    pub fn k(&self) -> nalgebra::Matrix3<f64> {
        nalgebra::Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }
}

/// How the undistorted camera is sized (COLMAP's `UndistortCameraOptions`, without the region of
/// interest and the size limit, which `image_undistorter` leaves off by default).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UndistortOptions {
    /// 0: no blank pixels in the output (crop); 1: every input pixel kept (blank borders).
    pub blank_pixels: f64,
    /// Bounds of the scale of the output size relative to the input size.
    pub min_scale: f64,
    pub max_scale: f64,
}

impl Default for UndistortOptions {
    /// COLMAP's defaults: 0, 0.2, 2.
    fn default() -> Self {
        Self { blank_pixels: 0.0, min_scale: 0.2, max_scale: 2.0 }
    }
}

impl UndistortOptions {
    /// Checks the values; the message names the field and the accepted range.
    pub fn validate(&self) -> Result<(), String> {
        if !(0.0..=1.0).contains(&self.blank_pixels) {
            return Err(format!("blank_pixels = {} must be in [0, 1] (default 0)", self.blank_pixels));
        }
        if !(self.min_scale > 0.0 && self.min_scale <= self.max_scale && self.max_scale.is_finite()) {
            return Err(format!(
                "min_scale = {}, max_scale = {}: need 0 < min_scale <= max_scale (defaults 0.2 and 2)",
                self.min_scale, self.max_scale
            ));
        }
        Ok(())
    }
}

impl LensCamera {
    /// The lens of a COLMAP camera. The message says what is wrong: an unsupported model, a
    /// parameter count that does not fit the model, or parameters that are not finite numbers
    /// with positive focal lengths.
    pub fn from_colmap(cam: &ColmapCamera) -> Result<Self, String> {
        let model = cam.model;
        if !Distortion::supports(model) {
            return Err(format!("the {} camera model is not undistorted by cdsmvs", model.name()));
        }
        let p = &cam.params;
        if p.len() != model.num_params() {
            return Err(format!(
                "a {} camera has {} parameters, this one {}",
                model.name(),
                model.num_params(),
                p.len()
            ));
        }
        if let Some(i) = p.iter().position(|v| !v.is_finite()) {
            return Err(format!("parameter {} of {:?} is {}, not a finite number", i + 1, p, p[i]));
        }
        let first = model.first_distortion();
        let (fx, fy, cx, cy) = if first == 3 { (p[0], p[0], p[1], p[2]) } else { (p[0], p[1], p[2], p[3]) };
        if !(fx > 0.0 && fy > 0.0) {
            return Err(format!("the focal length ({fx}, {fy}) must be positive"));
        }
        let (width, height) = (u32::try_from(cam.width), u32::try_from(cam.height));
        let (Ok(width), Ok(height)) = (width, height) else {
            return Err(format!("the size {}x{} is too large", cam.width, cam.height));
        };
        if width == 0 || height == 0 {
            return Err(format!("the size {width}x{height} is empty"));
        }
        Ok(Self {
            width,
            height,
            fx,
            fy,
            cx,
            cy,
            distortion: Distortion { model, params: p[first..].to_vec() },
        })
    }

    /// The same lens for images of `width x height` (the focal lengths and principal point scale
    /// with the size; the distortion acts on normalised points and does not change).
    pub fn resized(&self, width: u32, height: u32) -> Self {
        let sx = f64::from(width) / f64::from(self.width);
        let sy = f64::from(height) / f64::from(self.height);
        Self {
            width,
            height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
            distortion: self.distortion.clone(),
        }
    }

    /// The pixel of the undistorted normalised point `(u, v)`.
    pub fn world_to_image(&self, u: f64, v: f64) -> (f64, f64) {
        let (x, y) = self.distortion.distort(u, v);
        (self.fx * x + self.cx, self.fy * y + self.cy)
    }

    /// The undistorted normalised point of pixel `(x, y)`, if the model reaches it.
    pub fn image_to_world(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        self.distortion.undistort((x - self.cx) / self.fx, (y - self.cy) / self.fy)
    }

    /// The pinhole camera `image_undistorter` makes of this one with `opts`, or a message saying
    /// why there is none (border pixels the model cannot undistort, or a scale that is not a number).
    pub fn undistorted(&self, opts: &UndistortOptions) -> Result<PinholeCamera, String> {
        opts.validate()?;
        let ideal = PinholeCamera {
            width: self.width,
            height: self.height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
        };
        if self.distortion.model == CameraModel::SimplePinhole
            || self.distortion.model == CameraModel::Pinhole
        {
            return Ok(ideal);
        }
        let (w, h) = (f64::from(self.width), f64::from(self.height));
        // The border pixel centres in the ideal camera.
        let to_ideal = |x: f64, y: f64| -> Result<(f64, f64), String> {
            let (u, v) = self.image_to_world(x, y).ok_or_else(|| {
                format!(
                    "the border pixel ({x}, {y}) does not undistort: the distortion parameters {:?} fold the image \
                     over or send it behind the camera",
                    self.distortion.params
                )
            })?;
            Ok((ideal.fx * u + ideal.cx, ideal.fy * v + ideal.cy))
        };
        let mut left = (f64::MAX, f64::MIN);
        let mut right = (f64::MAX, f64::MIN);
        for row in 0..self.height {
            let y = f64::from(row) + 0.5;
            let (l, _) = to_ideal(0.5, y)?;
            let (r, _) = to_ideal(w - 0.5, y)?;
            left = (left.0.min(l), left.1.max(l));
            right = (right.0.min(r), right.1.max(r));
        }
        let mut top = (f64::MAX, f64::MIN);
        let mut bottom = (f64::MAX, f64::MIN);
        for col in 0..self.width {
            let x = f64::from(col) + 0.5;
            let (_, t) = to_ideal(x, 0.5)?;
            let (_, b) = to_ideal(x, h - 0.5)?;
            top = (top.0.min(t), top.1.max(t));
            bottom = (bottom.0.min(b), bottom.1.max(b));
        }
        let (cx, cy) = (ideal.cx, ideal.cy);
        let keep_all_x = (cx / (cx - left.0)).min((w - 0.5 - cx) / (right.1 - cx));
        let keep_all_y = (cy / (cy - top.0)).min((h - 0.5 - cy) / (bottom.1 - cy));
        let no_blank_x = (cx / (cx - left.1)).max((w - 0.5 - cx) / (right.0 - cx));
        let no_blank_y = (cy / (cy - top.1)).max((h - 0.5 - cy) / (bottom.0 - cy));
        let blend =
            |keep: f64, none: f64| 1.0 / (keep * opts.blank_pixels + none * (1.0 - opts.blank_pixels));
        let sx = blend(keep_all_x, no_blank_x);
        let sy = blend(keep_all_y, no_blank_y);
        if !(sx.is_finite() && sy.is_finite() && sx > 0.0 && sy > 0.0) {
            return Err(format!(
                "the undistorted size is not a number (scales {sx}, {sy}): the principal point ({cx}, {cy}) must lie \
                 inside the {}x{} image and the distortion parameters {:?} keep the borders around it",
                self.width, self.height, self.distortion.params
            ));
        }
        let clipped = |s: f64| s.clamp(opts.min_scale, opts.max_scale);
        if clipped(sx) != sx || clipped(sy) != sy {
            tracing::warn!(
                "{} camera {}x{}: the undistorted size scale ({sx:.3}, {sy:.3}) is clipped to [{}, {}] as COLMAP does; \
                 such strong distortion usually means wrong parameters",
                self.distortion.model.name(),
                self.width,
                self.height,
                opts.min_scale,
                opts.max_scale
            );
        }
        let (sx, sy) = (clipped(sx), clipped(sy));
        let width = (sx * w).max(1.0) as u32;
        let height = (sy * h).max(1.0) as u32;
        Ok(PinholeCamera {
            width,
            height,
            fx: ideal.fx,
            fy: ideal.fy,
            cx: cx * f64::from(width) / w,
            cy: cy * f64::from(height) / h,
        })
    }
}

/// How one view's pixels go from its distorted image to its pinhole view.
#[derive(Debug, Clone, PartialEq)]
pub struct Undistortion {
    /// The camera of the image files.
    pub source: LensCamera,
    /// The camera of the view (what the engine sees).
    pub target: PinholeCamera,
}

impl Undistortion {
    /// The distorted pixel (COLMAP's convention: pixel centres at `+0.5`) seen by the target's
    /// pixel `(col, row)`.
    fn source_pixel(&self, col: usize, row: usize) -> (f64, f64) {
        let t = &self.target;
        let u = (col as f64 + 0.5 - t.cx) / t.fx;
        let v = (row as f64 + 0.5 - t.cy) / t.fy;
        self.source.world_to_image(u, v)
    }

    /// A description of the lens for records and messages: model, size and parameters.
    pub fn describe(&self) -> String {
        let s = &self.source;
        format!(
            "{} {}x{} f=({:?}, {:?}) c=({:?}, {:?}) {:?}",
            s.distortion.model.name(),
            s.width,
            s.height,
            s.fx,
            s.fy,
            s.cx,
            s.cy,
            s.distortion.params
        )
    }

    /// The pinhole view of `rgb` (`[H, W, C]` at the source size), in COLMAP's two steps: the image
    /// is warped at the source size into the target camera scaled to that size (each pixel the
    /// bilinear interpolation, rounded, of the four source pixels around where it looks; black when
    /// those are not all inside the image), then resized to the target size with a triangle
    /// (bilinear) filter, widened when shrinking so that no pixel is skipped.
    pub fn image(&self, rgb: &Array3<u8>) -> Array3<u8> {
        let (h0, w0, c) = rgb.dim();
        let t = &self.target;
        let (sx, sy) = (w0 as f64 / f64::from(t.width), h0 as f64 / f64::from(t.height));
        let (fx, fy, cx, cy) = (t.fx * sx, t.fy * sy, t.cx * sx, t.cy * sy);
        let mut warped = vec![0u8; h0 * w0 * c];
        warped.par_chunks_mut(w0 * c).enumerate().for_each(|(row, line)| {
            for col in 0..w0 {
                let u = (col as f64 + 0.5 - cx) / fx;
                let v = (row as f64 + 0.5 - cy) / fy;
                let (px, py) = self.source.world_to_image(u, v);
                let (x, y) = (px - 0.5, py - 0.5);
                let (x0, y0) = (x.floor(), y.floor());
                if !(x0 >= 0.0 && y0 >= 0.0 && x0 + 1.0 < w0 as f64 && y0 + 1.0 < h0 as f64) {
                    continue;
                }
                let (ax, ay) = (x - x0, y - y0);
                let (x0, y0) = (x0 as usize, y0 as usize);
                for ch in 0..c {
                    let p = |yy: usize, xx: usize| f64::from(rgb[[yy, xx, ch]]);
                    let top = p(y0, x0) * (1.0 - ax) + p(y0, x0 + 1) * ax;
                    let bottom = p(y0 + 1, x0) * (1.0 - ax) + p(y0 + 1, x0 + 1) * ax;
                    let v = top * (1.0 - ay) + bottom * ay;
                    line[col * c + ch] = v.round().clamp(0.0, 255.0) as u8;
                }
            }
        });
        let warped =
            Array3::from_shape_vec((h0, w0, c), warped).unwrap_or_else(|_| Array3::zeros((h0, w0, c)));
        resize_triangle(&warped, t.height as usize, t.width as usize)
    }

    /// The pinhole view of a mask (`[H, W]` at the source size) by nearest neighbour; pixels that
    /// look outside the image are 0 (masked: nothing is known there).
    pub fn mask(&self, mask: &Array2<u8>) -> Array2<u8> {
        let (h0, w0) = mask.dim();
        let (tw, th) = (self.target.width as usize, self.target.height as usize);
        let mut out = Array2::<u8>::zeros((th, tw));
        out.axis_iter_mut(ndarray::Axis(0)).into_par_iter().enumerate().for_each(|(row, mut line)| {
            for col in 0..tw {
                let (px, py) = self.source_pixel(col, row);
                let (x, y) = (px.floor(), py.floor());
                if x >= 0.0 && y >= 0.0 && x < w0 as f64 && y < h0 as f64 {
                    line[col] = mask[[y as usize, x as usize]];
                }
            }
        });
        out
    }
}

/// Per output index: the first input index and the normalised weights of the inputs from there,
/// for a triangle filter from `n_in` to `n_out` samples (pixel centres at `+0.5`, support widened
/// by the shrink factor, edges renormalised).
fn triangle_taps(n_in: usize, n_out: usize) -> Vec<(usize, Vec<f64>)> {
    let scale = n_in as f64 / n_out as f64;
    let support = scale.max(1.0);
    (0..n_out)
        .map(|o| {
            let centre = (o as f64 + 0.5) * scale;
            let lo = ((centre - support).floor().max(0.0)) as usize;
            let hi = (((centre + support).ceil()) as usize).min(n_in);
            let mut w: Vec<f64> =
                (lo..hi).map(|i| (1.0 - ((i as f64 + 0.5 - centre) / support).abs()).max(0.0)).collect();
            let sum: f64 = w.iter().sum();
            if sum > 0.0 {
                w.iter_mut().for_each(|v| *v /= sum);
            }
            (lo, w)
        })
        .collect()
}

/// `img` (`[H, W, C]`) resized to `[out_h, out_w, C]` with a triangle filter, rows then columns,
/// rounded once at the end.
pub fn resize_triangle(img: &Array3<u8>, out_h: usize, out_w: usize) -> Array3<u8> {
    let (h, w, c) = img.dim();
    if (h, w) == (out_h, out_w) {
        return img.clone();
    }
    let xt = triangle_taps(w, out_w);
    let yt = triangle_taps(h, out_h);
    // Horizontal pass: [h, out_w, c] in floats.
    let mut mid = vec![0f64; h * out_w * c];
    mid.par_chunks_mut(out_w * c).enumerate().for_each(|(y, line)| {
        for (x, (lo, wts)) in xt.iter().enumerate() {
            for ch in 0..c {
                line[x * c + ch] =
                    wts.iter().enumerate().map(|(k, wt)| wt * f64::from(img[[y, lo + k, ch]])).sum();
            }
        }
    });
    let mut out = vec![0u8; out_h * out_w * c];
    out.par_chunks_mut(out_w * c).enumerate().for_each(|(y, line)| {
        let (lo, wts) = &yt[y];
        for (i, o) in line.iter_mut().enumerate() {
            let v: f64 = wts.iter().enumerate().map(|(k, wt)| wt * mid[(lo + k) * out_w * c + i]).sum();
            *o = v.round().clamp(0.0, 255.0) as u8;
        }
    });
    Array3::from_shape_vec((out_h, out_w, c), out).unwrap_or_else(|_| Array3::zeros((out_h, out_w, c)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera(model: CameraModel, params: &[f64]) -> ColmapCamera {
        ColmapCamera { id: 1, model, width: 400, height: 300, params: params.to_vec() }
    }

    #[test]
    fn pinhole_cameras_stay_as_they_are() {
        let lens =
            LensCamera::from_colmap(&camera(CameraModel::Pinhole, &[350.0, 360.0, 200.0, 150.0])).unwrap();
        let p = lens.undistorted(&UndistortOptions::default()).unwrap();
        assert_eq!((p.width, p.height, p.fx, p.fy, p.cx, p.cy), (400, 300, 350.0, 360.0, 200.0, 150.0));
        let u = Undistortion { source: lens, target: p };
        let img = Array3::from_shape_fn((300, 400, 3), |(y, x, c)| ((x + 2 * y + c) % 256) as u8);
        let out = u.image(&img);
        // Identity resampling, but the last row and column have no right or lower neighbour.
        assert_eq!(out.slice(ndarray::s![..299, ..399, ..]), img.slice(ndarray::s![..299, ..399, ..]));
        assert!(out.slice(ndarray::s![299, .., ..]).iter().all(|&v| v == 0));
        let m = Array2::from_shape_fn((300, 400), |(y, x)| u8::from((x + y) % 3 == 0));
        assert_eq!(u.mask(&m), m);
    }

    #[test]
    fn barrel_distortion_grows_the_view_and_pincushion_shrinks_it() {
        let opts = UndistortOptions::default();
        let barrel =
            LensCamera::from_colmap(&camera(CameraModel::SimpleRadial, &[350.0, 200.0, 150.0, -0.1]))
                .unwrap()
                .undistorted(&opts)
                .unwrap();
        assert!(barrel.width > 400 && barrel.height > 300, "{barrel:?}");
        assert_eq!((barrel.fx, barrel.fy), (350.0, 350.0));
        assert!((barrel.cx - 200.0 * f64::from(barrel.width) / 400.0).abs() < 1e-12);
        let pin = LensCamera::from_colmap(&camera(CameraModel::SimpleRadial, &[350.0, 200.0, 150.0, 0.1]))
            .unwrap()
            .undistorted(&opts)
            .unwrap();
        assert!(pin.width < 400 && pin.height < 300, "{pin:?}");
    }

    #[test]
    fn bad_parameters_are_refused_with_a_reason() {
        let e = LensCamera::from_colmap(&camera(CameraModel::SimpleRadial, &[350.0, 200.0, 150.0, f64::NAN]))
            .unwrap_err();
        assert!(e.contains("not a finite number"), "{e}");
        let e = LensCamera::from_colmap(&camera(CameraModel::SimpleRadial, &[350.0, 200.0])).unwrap_err();
        assert!(e.contains("has 4 parameters"), "{e}");
        let e = LensCamera::from_colmap(&camera(CameraModel::Fov, &[350.0, 350.0, 200.0, 150.0, 0.9]))
            .unwrap_err();
        assert!(e.contains("FOV"), "{e}");
        let e = LensCamera::from_colmap(&camera(
            CameraModel::OpenCv,
            &[0.0, 350.0, 200.0, 150.0, 0.0, 0.0, 0.0, 0.0],
        ))
        .unwrap_err();
        assert!(e.contains("focal length"), "{e}");
        // Barrel distortion so strong that the image corners fold over.
        let fold = LensCamera::from_colmap(&camera(CameraModel::SimpleRadial, &[200.0, 200.0, 150.0, -2.0]))
            .unwrap();
        let e = fold.undistorted(&UndistortOptions::default()).unwrap_err();
        assert!(e.contains("does not undistort"), "{e}");
        let bad = UndistortOptions { min_scale: 3.0, ..Default::default() };
        assert!(bad.validate().unwrap_err().contains("min_scale"));
    }
}
