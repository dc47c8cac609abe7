//! COLMAP sparse models as scenes: `cameras`, `images` and `points3D` in COLMAP's text (`.txt`)
//! or binary (`.bin`) format, plus the folder of the images they name.
//!
//! Accepted layouts (see [`locate`]):
//!
//! ```text
//! MODEL/{cameras,images,points3D}.{bin,txt}    a model folder; images in MODEL/images, MODEL/../images
//!                                              or MODEL/../../images (COLMAP's project layout)
//! WS/sparse/{cameras,...}.bin + WS/images/     COLMAP's undistorted dense workspace (image_undistorter)
//! PROJECT/sparse/0/... + PROJECT/images/       a mapper project (sparse/0 unless it is the only one)
//! PROJECT/dense/0/{sparse,images}/             an automatic_reconstructor project (preferred over sparse/)
//! ```
//!
//! Pinhole cameras (`PINHOLE`, `SIMPLE_PINHOLE`, or a model whose distortion parameters are all
//! zero) are read as they are. Distorted ones (`SIMPLE_RADIAL`, `RADIAL`, `OPENCV`, `FULL_OPENCV`,
//! `OPENCV_FISHEYE`, `SIMPLE_RADIAL_FISHEYE`, `RADIAL_FISHEYE`, `THIN_PRISM_FISHEYE`) become the
//! pinhole views `colmap image_undistorter` would make ([`undistort`]): the view's camera is the
//! undistorted one and its image is resampled when loaded. Other models (`FOV`,
//! `RAD_TAN_THIN_PRISM_FISHEYE`) are refused with the `colmap image_undistorter` command that fixes it.
//! K is taken as COLMAP stores it, with no half-pixel shift: COLMAP's own dense stereo, the
//! colmap2mvsnet convention and [`crate::io::colmap_workspace`] all use the pixel `(col, row)` as the
//! image point `(col, row)`, so a workspace written by `--colmap-workspace` reopens with the same
//! cameras.
//!
//! Depth range of a view: the depths (camera z) of the sparse points it observes, from the
//! [`SceneOptions::depth_percentile`](crate::scene::SceneOptions::depth_percentile)-th to the `(100 - p)`-th percentile, widened by
//! [`SceneOptions::depth_margin`](crate::scene::SceneOptions::depth_margin) (`min = near (1 - m)`, `max = far (1 + m)`; 1 % and 0.25 by default,
//! the colmap2mvsnet convention), split into [`SceneOptions::numdepth`](crate::scene::SceneOptions::numdepth) intervals. A view that
//! observes no point is an error naming the image (its range cannot be known). A model with no
//! points at all falls back, with a warning, to ranges from the overlap of the view frustums and
//! to view selection from the camera geometry.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix4, Quaternion, UnitQuaternion, Vector3};

use crate::error::{Error, Result};

mod binary;
pub mod distortion;
mod scene_of_model;
mod text;
pub mod undistort;

pub use binary::*;
pub use scene_of_model::{open, scene_from_model};
pub use text::*;

/// COLMAP's camera models, with their ids and parameter counts (`colmap/sensor/models.h`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CameraModel {
    SimplePinhole,
    Pinhole,
    SimpleRadial,
    Radial,
    OpenCv,
    OpenCvFisheye,
    FullOpenCv,
    Fov,
    SimpleRadialFisheye,
    RadialFisheye,
    ThinPrismFisheye,
    RadTanThinPrismFisheye,
}

const MODELS: [(CameraModel, i32, &str, usize); 12] = [
    (CameraModel::SimplePinhole, 0, "SIMPLE_PINHOLE", 3),
    (CameraModel::Pinhole, 1, "PINHOLE", 4),
    (CameraModel::SimpleRadial, 2, "SIMPLE_RADIAL", 4),
    (CameraModel::Radial, 3, "RADIAL", 5),
    (CameraModel::OpenCv, 4, "OPENCV", 8),
    (CameraModel::OpenCvFisheye, 5, "OPENCV_FISHEYE", 8),
    (CameraModel::FullOpenCv, 6, "FULL_OPENCV", 12),
    (CameraModel::Fov, 7, "FOV", 5),
    (CameraModel::SimpleRadialFisheye, 8, "SIMPLE_RADIAL_FISHEYE", 4),
    (CameraModel::RadialFisheye, 9, "RADIAL_FISHEYE", 5),
    (CameraModel::ThinPrismFisheye, 10, "THIN_PRISM_FISHEYE", 12),
    (CameraModel::RadTanThinPrismFisheye, 11, "RAD_TAN_THIN_PRISM_FISHEYE", 16),
];

impl CameraModel {
    /// The model of a `cameras.bin` model id.
    pub fn from_id(id: i32) -> Option<Self> {
        MODELS.iter().find(|m| m.1 == id).map(|m| m.0)
    }

    /// The model of a `cameras.txt` model name (`PINHOLE`, ...).
    pub fn from_name(name: &str) -> Option<Self> {
        MODELS.iter().find(|m| m.2 == name).map(|m| m.0)
    }

    fn entry(self) -> &'static (CameraModel, i32, &'static str, usize) {
        // Every variant is listed in MODELS.
        MODELS.iter().find(|m| m.0 == self).unwrap_or(&MODELS[1])
    }

    pub fn id(self) -> i32 {
        self.entry().1
    }

    pub fn name(self) -> &'static str {
        self.entry().2
    }

    /// Number of parameters COLMAP stores for the model.
    pub fn num_params(self) -> usize {
        self.entry().3
    }

    /// Index of the first distortion parameter (the ones before are focal lengths and principal point).
    fn first_distortion(self) -> usize {
        match self {
            CameraModel::SimplePinhole | CameraModel::SimpleRadial | CameraModel::Radial => 3,
            CameraModel::SimpleRadialFisheye | CameraModel::RadialFisheye => 3,
            _ => 4,
        }
    }

    /// Fisheye models are not pinhole even with zero distortion.
    fn is_fisheye(self) -> bool {
        matches!(
            self,
            CameraModel::OpenCvFisheye
                | CameraModel::SimpleRadialFisheye
                | CameraModel::RadialFisheye
                | CameraModel::ThinPrismFisheye
                | CameraModel::RadTanThinPrismFisheye
        )
    }
}

/// One camera (intrinsics) of a model.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapCamera {
    pub id: u32,
    pub model: CameraModel,
    pub width: u64,
    pub height: u64,
    /// The model's parameters in COLMAP's order (`PINHOLE`: fx fy cx cy).
    pub params: Vec<f64>,
}

impl ColmapCamera {
    /// The pinhole K of the camera, or `None` when the model distorts (non-zero distortion or fisheye).
    pub fn pinhole_k(&self) -> Option<Matrix3<f64>> {
        if self.model.is_fisheye() || self.params.len() != self.model.num_params() {
            return None;
        }
        let p = &self.params;
        if p[self.model.first_distortion()..].iter().any(|&d| d != 0.0) {
            return None;
        }
        let (fx, fy, cx, cy) = if self.model.first_distortion() == 3 {
            (p[0], p[0], p[1], p[2])
        } else {
            (p[0], p[1], p[2], p[3])
        };
        Some(Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0))
    }
}

/// A keypoint of an image and the 3D point it observes, if any.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point2D {
    pub xy: [f64; 2],
    pub point3d_id: Option<u64>,
}

/// One registered image: its pose (world to camera) and keypoints.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapImage {
    pub id: u32,
    /// Rotation world to camera as a quaternion `(w, x, y, z)`.
    pub qvec: [f64; 4],
    /// Translation world to camera.
    pub tvec: [f64; 3],
    pub camera_id: u32,
    /// File name relative to the image folder (may contain `/`).
    pub name: String,
    pub points2d: Vec<Point2D>,
}

impl ColmapImage {
    /// The world-to-camera 4x4 of the image (the quaternion is normalised first).
    pub fn extrinsic(&self) -> Matrix4<f64> {
        let [w, x, y, z] = self.qvec;
        let r = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)).to_rotation_matrix();
        let mut e = Matrix4::identity();
        e.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        e.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::from(self.tvec));
        e
    }
}

/// An element of a 3D point's track: the image and the index of its keypoint there.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrackElement {
    pub image_id: u32,
    pub point2d_idx: u32,
}

/// A triangulated sparse point.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapPoint3D {
    pub id: u64,
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    pub error: f64,
    pub track: Vec<TrackElement>,
}

/// Which files a model folder holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelFormat {
    Text,
    Binary,
}

/// A COLMAP sparse model, keyed by COLMAP's ids.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ColmapModel {
    pub cameras: BTreeMap<u32, ColmapCamera>,
    pub images: BTreeMap<u32, ColmapImage>,
    pub points: BTreeMap<u64, ColmapPoint3D>,
}

const INVALID_POINT3D: u64 = u64::MAX;

// ---------------------------------------------------------------------------------------------
// Whole models

/// The format of the model in `dir`: binary when `cameras.bin` and `images.bin` are there (COLMAP's
/// default), else text when `cameras.txt` and `images.txt` are.
pub fn model_format(dir: &Path) -> Option<ModelFormat> {
    let has = |f: &str| dir.join(f).is_file();
    if has("cameras.bin") && has("images.bin") {
        Some(ModelFormat::Binary)
    } else if has("cameras.txt") && has("images.txt") {
        Some(ModelFormat::Text)
    } else {
        None
    }
}

impl ColmapModel {
    /// Reads the model in `dir` (binary preferred when both are present) and checks that its ids
    /// refer to each other. A missing `points3D` file reads as a model without points (warning).
    pub fn read(dir: &Path) -> Result<Self> {
        let format = model_format(dir).ok_or_else(|| {
            Error::Scene(format!(
                "{}: no COLMAP model here (expected cameras.bin + images.bin or cameras.txt + images.txt)",
                dir.display()
            ))
        })?;
        Self::read_format(dir, format)
    }

    /// Reads the model in `dir` in the given format.
    pub fn read_format(dir: &Path, format: ModelFormat) -> Result<Self> {
        let ext = match format {
            ModelFormat::Binary => "bin",
            ModelFormat::Text => "txt",
        };
        let file = |stem: &str| dir.join(format!("{stem}.{ext}"));
        let (cameras, images) = match format {
            ModelFormat::Binary => (read_cameras_bin(&file("cameras"))?, read_images_bin(&file("images"))?),
            ModelFormat::Text => (read_cameras_text(&file("cameras"))?, read_images_text(&file("images"))?),
        };
        let points_path = file("points3D");
        let points = if points_path.is_file() {
            match format {
                ModelFormat::Binary => read_points3d_bin(&points_path)?,
                ModelFormat::Text => read_points3d_text(&points_path)?,
            }
        } else {
            tracing::warn!("{}: missing; reading the model without sparse points", points_path.display());
            BTreeMap::new()
        };
        let model = ColmapModel { cameras, images, points };
        model.check(dir, ext)?;
        Ok(model)
    }

    fn check(&self, dir: &Path, ext: &str) -> Result<()> {
        let images_path = dir.join(format!("images.{ext}"));
        for im in self.images.values() {
            if !self.cameras.contains_key(&im.camera_id) {
                return Err(Error::Scene(format!(
                    "{}: image {} ({}) uses camera {}, which cameras.{ext} does not define; the model is inconsistent",
                    images_path.display(),
                    im.id,
                    im.name,
                    im.camera_id
                )));
            }
        }
        let points_path = dir.join(format!("points3D.{ext}"));
        for p in self.points.values() {
            if let Some(e) = p.track.iter().find(|e| !self.images.contains_key(&e.image_id)) {
                return Err(Error::Scene(format!(
                    "{}: point {} is seen by image {}, which images.{ext} does not define; the model is inconsistent",
                    points_path.display(),
                    p.id,
                    e.image_id
                )));
            }
        }
        Ok(())
    }

    /// Writes `cameras.bin`, `images.bin` and `points3D.bin` into `dir` (created if needed).
    pub fn write_binary(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let mut b = Vec::new();
        b.extend((self.cameras.len() as u64).to_le_bytes());
        for c in self.cameras.values() {
            b.extend(c.id.to_le_bytes());
            b.extend(c.model.id().to_le_bytes());
            b.extend(c.width.to_le_bytes());
            b.extend(c.height.to_le_bytes());
            for p in &c.params {
                b.extend(p.to_le_bytes());
            }
        }
        write_file(&dir.join("cameras.bin"), &b)?;

        let mut b = Vec::new();
        b.extend((self.images.len() as u64).to_le_bytes());
        for im in self.images.values() {
            b.extend(im.id.to_le_bytes());
            for v in im.qvec.iter().chain(&im.tvec) {
                b.extend(v.to_le_bytes());
            }
            b.extend(im.camera_id.to_le_bytes());
            b.extend(im.name.as_bytes());
            b.push(0);
            b.extend((im.points2d.len() as u64).to_le_bytes());
            for p in &im.points2d {
                b.extend(p.xy[0].to_le_bytes());
                b.extend(p.xy[1].to_le_bytes());
                b.extend(p.point3d_id.unwrap_or(INVALID_POINT3D).to_le_bytes());
            }
        }
        write_file(&dir.join("images.bin"), &b)?;

        let mut b = Vec::new();
        b.extend((self.points.len() as u64).to_le_bytes());
        for p in self.points.values() {
            b.extend(p.id.to_le_bytes());
            for v in &p.xyz {
                b.extend(v.to_le_bytes());
            }
            b.extend(p.rgb);
            b.extend(p.error.to_le_bytes());
            b.extend((p.track.len() as u64).to_le_bytes());
            for e in &p.track {
                b.extend(e.image_id.to_le_bytes());
                b.extend(e.point2d_idx.to_le_bytes());
            }
        }
        write_file(&dir.join("points3D.bin"), &b)
    }

    /// Writes `cameras.txt`, `images.txt` and `points3D.txt` into `dir` (created if needed), with
    /// numbers that read back exactly.
    pub fn write_text(&self, dir: &Path) -> Result<()> {
        use std::fmt::Write as _;
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let mut s = String::from("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n");
        let _ = writeln!(s, "# Number of cameras: {}", self.cameras.len());
        for c in self.cameras.values() {
            let _ = write!(s, "{} {} {} {}", c.id, c.model.name(), c.width, c.height);
            for p in &c.params {
                let _ = write!(s, " {p:?}");
            }
            s.push('\n');
        }
        write_file(&dir.join("cameras.txt"), s.as_bytes())?;

        let mut s = String::from(
            "# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
        );
        let _ = writeln!(s, "# Number of images: {}", self.images.len());
        for im in self.images.values() {
            let [qw, qx, qy, qz] = im.qvec;
            let [tx, ty, tz] = im.tvec;
            let _ = writeln!(
                s,
                "{} {qw:?} {qx:?} {qy:?} {qz:?} {tx:?} {ty:?} {tz:?} {} {}",
                im.id, im.camera_id, im.name
            );
            let pts: Vec<String> = im
                .points2d
                .iter()
                .map(|p| format!("{:?} {:?} {}", p.xy[0], p.xy[1], p.point3d_id.map_or(-1, |i| i as i64)))
                .collect();
            s.push_str(&pts.join(" "));
            s.push('\n');
        }
        write_file(&dir.join("images.txt"), s.as_bytes())?;

        let mut s = String::from(
            "# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n",
        );
        let _ = writeln!(s, "# Number of points: {}", self.points.len());
        for p in self.points.values() {
            let [x, y, z] = p.xyz;
            let [r, g, b] = p.rgb;
            let _ = write!(s, "{} {x:?} {y:?} {z:?} {r} {g} {b} {:?}", p.id, p.error);
            for e in &p.track {
                let _ = write!(s, " {} {}", e.image_id, e.point2d_idx);
            }
            s.push('\n');
        }
        write_file(&dir.join("points3D.txt"), s.as_bytes())
    }
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    crate::io::depth_maps::write_atomic(path, |w| w.write_all(bytes).map_err(|e| Error::io(path, e)))
}

// ---------------------------------------------------------------------------------------------
// Layout and scene

/// Where a COLMAP scene's model and images are.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapLayout {
    /// Folder with `cameras.*`, `images.*`, `points3D.*`.
    pub model_dir: PathBuf,
    /// Folder the image names are relative to.
    pub image_dir: PathBuf,
    pub format: ModelFormat,
}

/// Numbered model folders under `dir` (`0`, `1`, ...) that hold a model, in numeric order.
fn numbered_models(dir: &Path, inner: &str) -> Vec<PathBuf> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut found: Vec<(u64, PathBuf)> = rd
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let n: u64 = e.file_name().to_str()?.parse().ok()?;
            let p = e.path().join(inner);
            model_format(&p).is_some().then_some((n, e.path()))
        })
        .collect();
    found.sort();
    found.into_iter().map(|(_, p)| p).collect()
}

fn pick_numbered(parent: &Path, found: Vec<PathBuf>) -> Option<PathBuf> {
    let first = found.first()?.clone();
    if found.len() > 1 {
        tracing::warn!(
            "{}: {} reconstructions ({}); using {} — pass another one's folder as the scene to use it instead",
            parent.display(),
            found.len(),
            found.iter().filter_map(|p| p.file_name()).map(|n| n.to_string_lossy().into_owned()).collect::<Vec<_>>().join(", "),
            first.display()
        );
    }
    Some(first)
}

/// Finds the model and image folders of a COLMAP scene at `path` (see the module documentation),
/// or `None` when `path` holds none. `image_dir` overrides the image folder.
pub fn locate(path: &Path, image_dir: Option<&Path>) -> Option<ColmapLayout> {
    let (model_dir, default_images): (PathBuf, Vec<PathBuf>) = if model_format(path).is_some() {
        let mut cands = vec![path.join("images")];
        if let Some(p) = path.parent() {
            cands.push(p.join("images"));
            if let Some(pp) = p.parent() {
                cands.push(pp.join("images"));
            }
        }
        (path.to_path_buf(), cands)
    } else if model_format(&path.join("sparse")).is_some() {
        (path.join("sparse"), vec![path.join("images")])
    } else if let Some(dense) =
        pick_numbered(&path.join("dense"), numbered_models(&path.join("dense"), "sparse"))
    {
        (dense.join("sparse"), vec![dense.join("images")])
    } else if let Some(model) = pick_numbered(&path.join("sparse"), numbered_models(&path.join("sparse"), ""))
    {
        (model, vec![path.join("images")])
    } else {
        return None;
    };
    let image_dir = match image_dir {
        Some(d) => d.to_path_buf(),
        None => {
            default_images.iter().find(|d| d.is_dir()).cloned().unwrap_or_else(|| default_images[0].clone())
        }
    };
    let format = model_format(&model_dir)?;
    Some(ColmapLayout { model_dir, image_dir, format })
}
