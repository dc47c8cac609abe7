//! The fused cloud as a COLMAP sparse model: what Gaussian-splatting and NeRF trainers take as
//! their cameras and initial points.
//!
//! ```text
//! DIR/cameras.bin    one camera per image (COLMAP 3.x binary): PINHOLE, or the image file's own
//!                    lens model where it distorts (see [`SparseImage::lens`])
//! DIR/images.bin     poses, image names, and per image the pixels of the tracks (points2D)
//! DIR/points3D.bin   the fused points: position, colour, mean reprojection error, track
//! DIR/points3D.ply   the same points with normals: float x y z nx ny nz, uchar red green blue
//! ```
//!
//! Each point's track is the views, and their pixels, that confirmed it in fusion
//! ([`crate::fusion::Tracks`]: the reference pixel and every agreeing pixel, the pixels averaged
//! into the point). Pixels are written in each image's own camera ([`SparseImage::camera`]): a
//! track pixel `(x, y)` of the depth map's camera becomes `K_image K_depth^-1 (x, y, 1)`. The
//! pixel convention is the one of [`crate::scene`]'s COLMAP reader and of
//! [`crate::io::colmap_workspace`]: K as stored, pixel `(col, row)` is the image point `(col, row)`,
//! so a model written here reopens as a scene with the same cameras.
//!
//! Sizes: `points3D.bin` holds 51 bytes a point plus 8 a track element, `images.bin` 24 bytes a
//! track element, `points3D.ply` 27 bytes a point ([`SparseModelOptions::max_points`] bounds them).

use std::io::Write;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

use crate::error::{Error, Result};
use crate::fusion::{FusedCloud, TrackElement};
use crate::geometry::camera::Camera;
use crate::io::colmap_workspace::{pinhole_check, rotation_of_camera};
use crate::io::ply::{write_atomically, write_ply_points, PlyFormat};
use crate::scene::colmap::distortion::Distortion;

/// One image of the model.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseImage {
    /// The image's name as the trainer finds it in its image folder (e.g. `00000003.jpg`).
    pub name: String,
    /// Camera of the image at `width x height` (written to `cameras.bin`).
    pub camera: Camera,
    pub width: u32,
    pub height: u32,
    /// Camera of the depth map whose pixels the cloud's tracks name (same pose as `camera`).
    pub track_camera: Camera,
    /// The lens of the image file when it distorts (a distorted COLMAP camera, undistorted on
    /// load: `camera` is then the undistorted view's). `cameras.bin` then holds this lens in its
    /// own COLMAP model at the file's size, and the track pixels are the file's (distorted)
    /// pixels, so the model matches the images it names.
    pub lens: Option<crate::scene::colmap::undistort::LensCamera>,
}

/// How to write the model.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SparseModelOptions {
    /// At most this many points (`--sparse-max-points`); a larger cloud is thinned to exactly this
    /// many, evenly over the fusion order (`floor(k * len / max)`, deterministic). `None`: all.
    pub max_points: Option<usize>,
}

impl SparseModelOptions {
    pub fn validate(&self) -> Result<()> {
        if self.max_points == Some(0) {
            return Err(Error::InvalidOption {
                name: "--sparse-max-points",
                value: "0".into(),
                msg: "must be at least 1 (leave it out to keep every point)".into(),
            });
        }
        Ok(())
    }
}

/// What was written.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseModel {
    pub root: PathBuf,
    pub num_images: usize,
    pub num_points: usize,
    /// Track elements over all points (= points2D over all images).
    pub num_observations: usize,
    /// Bytes of the four files.
    pub bytes: u64,
}

/// The image names of `scene`'s views `refs` for a workspace or a sparse model: each image file's
/// own name (e.g. `00000003.jpg`); where two views' files share a name (images in several
/// folders), or a view has no file (an in-memory scene), the view names with the file's extension.
pub fn image_names(scene: &crate::Scene, refs: &[usize]) -> Vec<String> {
    let own: Vec<Option<String>> = refs
        .iter()
        .map(|&r| {
            let p = &scene.views[r].image_path;
            p.is_file().then(|| p.file_name().map(|n| n.to_string_lossy().into_owned())).flatten()
        })
        .collect();
    // Unique letter case aside: `A.jpg` and `a.jpg` are one file on a case-insensitive file system.
    let mut sorted: Vec<String> = own.iter().flatten().map(|n| n.to_lowercase()).collect();
    sorted.sort();
    let unique = own.iter().all(Option::is_some) && sorted.windows(2).all(|w| w[0] != w[1]);
    if unique {
        return own.into_iter().flatten().collect();
    }
    refs.iter()
        .map(|&r| {
            let v = &scene.views[r];
            match v.image_path.extension().filter(|_| v.image_path.is_file()) {
                Some(ext) => format!("{}.{}", v.name, ext.to_string_lossy()),
                None => format!("{}.png", v.name),
            }
        })
        .collect()
}

/// The images of a sparse model of the fusion `views`, view `i` estimated from scene view
/// `refs[i]`: each image's own name ([`image_names`]), its camera at its stored size, and the
/// depth map's camera for the tracks.
pub fn sparse_images(
    scene: &crate::Scene,
    refs: &[usize],
    views: &[crate::fusion::FusionView],
) -> Vec<SparseImage> {
    sparse_images_of(scene, refs, views.iter().map(|v| v.camera.clone()))
}

/// [`sparse_images`] with the depth maps' cameras given one per view of `refs` (a depth store's
/// records, say).
pub fn sparse_images_of(
    scene: &crate::Scene,
    refs: &[usize],
    depth_cameras: impl IntoIterator<Item = Camera>,
) -> Vec<SparseImage> {
    image_names(scene, refs)
        .into_iter()
        .zip(refs.iter().zip(depth_cameras))
        .map(|(name, (&r, track_camera))| {
            let v = &scene.views[r];
            SparseImage {
                name,
                camera: v.camera.clone(),
                width: v.width,
                height: v.height,
                track_camera,
                lens: v.undistortion.as_ref().map(|u| u.source.clone()),
            }
        })
        .collect()
}

/// A lens's COLMAP parameters in its model's order: the focal length(s), the principal point, then
/// the distortion.
fn lens_params(lens: &crate::scene::colmap::undistort::LensCamera) -> Vec<f64> {
    let model = lens.distortion.model;
    let single_focal = model.num_params() - Distortion::num_params(model) == 3;
    let mut p =
        if single_focal { vec![lens.fx, lens.cx, lens.cy] } else { vec![lens.fx, lens.fy, lens.cx, lens.cy] };
    p.extend(&lens.distortion.params);
    p
}

fn model_err(root: &Path, msg: impl std::fmt::Display) -> Error {
    Error::Output { path: root.to_path_buf(), msg: msg.to_string() }
}

/// The indices kept under a budget of `max` points out of `len` (all when `max >= len`).
pub fn subsample_indices(len: usize, max: Option<usize>) -> Vec<usize> {
    match max {
        Some(m) if m < len => (0..m).map(|k| ((k as u128 * len as u128) / m as u128) as usize).collect(),
        _ => (0..len).collect(),
    }
}

/// The images of a model, checked, with what writing their records needs: per image the map from
/// depth-map pixels to image pixels (`K_image K_depth^-1`) and the rotation as a quaternion. One
/// home for the byte layout of `cameras.bin`, the `images.bin` records and the `points3D.bin`
/// records, used by [`write_sparse_model`] (the cloud in memory) and the merge's streamed writer
/// ([`crate::store::parts_outputs::SparseSink`]), which write the same bytes.
pub(crate) struct ModelImages {
    pub(crate) images: Vec<SparseImage>,
    maps: Vec<Matrix3<f64>>,
    quats: Vec<UnitQuaternion<f64>>,
}

impl ModelImages {
    /// Checks `images` (names, sizes, lenses, poses) for a model written into `root`.
    pub(crate) fn check(root: &Path, images: Vec<SparseImage>) -> Result<Self> {
        if images.is_empty() {
            return Err(model_err(root, "no images"));
        }
        let mut names: Vec<&str> = images.iter().map(|i| i.name.as_str()).collect();
        names.sort_unstable();
        if let Some(w) = names.windows(2).find(|w| w[0] == w[1]) {
            return Err(model_err(
                root,
                format!("two images are named {}; image names must be unique", w[0]),
            ));
        }
        let mut maps = Vec::with_capacity(images.len());
        let mut quats = Vec::with_capacity(images.len());
        for (i, im) in images.iter().enumerate() {
            if im.name.is_empty() || im.name.contains('\0') {
                return Err(model_err(
                    root,
                    format!("image {i}: name {:?} is empty or holds a NUL", im.name),
                ));
            }
            if im.width == 0 || im.height == 0 {
                return Err(model_err(
                    root,
                    format!("image {} has no pixels ({}x{})", im.name, im.width, im.height),
                ));
            }
            pinhole_check(i, &im.name, &im.camera, im.height as usize)?;
            let rot = rotation_of_camera(i, &im.name, &im.camera)?;
            let pose_gap = (im.camera.extrinsic - im.track_camera.extrinsic).abs().max();
            if pose_gap >= 1e-6 * (1.0 + im.camera.translation().norm()) {
                return Err(model_err(
                    root,
                    format!("image {}: the depth map's camera has another pose than the image's", im.name),
                ));
            }
            let inv = im.track_camera.k.try_inverse().ok_or_else(|| {
                model_err(root, format!("image {}: the depth map's intrinsics are singular", im.name))
            })?;
            maps.push(im.camera.k * inv);
            quats.push(UnitQuaternion::from_rotation_matrix(&rot));
        }
        Ok(Self { images, maps, quats })
    }

    pub(crate) fn len(&self) -> usize {
        self.images.len()
    }

    /// A pixel of image `i`'s (undistorted) camera as a pixel of its file: through the lens when it
    /// distorts (COLMAP's coordinates are the pixel index plus 0.5, the lens works in them).
    fn file_px(&self, i: usize, (x, y): (f64, f64)) -> (f64, f64) {
        match &self.images[i].lens {
            None => (x, y),
            Some(lens) => {
                let k = &self.images[i].camera.k;
                let (u, v) = ((x + 0.5 - k[(0, 2)]) / k[(0, 0)], (y + 0.5 - k[(1, 2)]) / k[(1, 1)]);
                let (sx, sy) = lens.world_to_image(u, v);
                (sx - 0.5, sy - 0.5)
            }
        }
    }

    /// A track element's depth-map pixel as a pixel of its image's file.
    pub(crate) fn track_px(&self, e: &TrackElement) -> (f64, f64) {
        let i = e.view as usize;
        let q = self.maps[i] * Vector3::new(e.x as f64, e.y as f64, 1.0);
        self.file_px(i, (q.x / q.z, q.y / q.z))
    }

    /// `cameras.bin`.
    pub(crate) fn write_cameras(&self, path: &Path) -> Result<()> {
        write_atomically(path, |w| {
            w.write_all(&(self.images.len() as u64).to_le_bytes())?;
            for (i, im) in self.images.iter().enumerate() {
                let k = &im.camera.k;
                w.write_all(&((i + 1) as u32).to_le_bytes())?;
                let (model, width, height, params) = match &im.lens {
                    None => (1i32, im.width, im.height, vec![k[(0, 0)], k[(1, 1)], k[(0, 2)], k[(1, 2)]]),
                    Some(lens) => (lens.distortion.model.id(), lens.width, lens.height, lens_params(lens)),
                };
                w.write_all(&model.to_le_bytes())?; // 1: PINHOLE
                w.write_all(&(width as u64).to_le_bytes())?;
                w.write_all(&(height as u64).to_le_bytes())?;
                for v in params {
                    w.write_all(&v.to_le_bytes())?;
                }
            }
            Ok(())
        })
    }

    /// Image `i`'s record of `images.bin` up to its points2D count; the `points2d` entries follow
    /// (x, y as f64, the point3D id as u64).
    pub(crate) fn image_header(&self, i: usize, points2d: u64, buf: &mut Vec<u8>) {
        let (im, q) = (&self.images[i], &self.quats[i]);
        let t = im.camera.translation();
        buf.extend_from_slice(&((i + 1) as u32).to_le_bytes());
        for c in [q.w, q.i, q.j, q.k, t.x, t.y, t.z] {
            buf.extend_from_slice(&c.to_le_bytes());
        }
        buf.extend_from_slice(&((i + 1) as u32).to_le_bytes());
        buf.extend_from_slice(im.name.as_bytes());
        buf.push(0);
        buf.extend_from_slice(&points2d.to_le_bytes());
    }

    /// A point's record of `points3D.bin` (id from 1): position, colour, mean reprojection error
    /// and its track, each element naming its image's next points2D entry (`next2d`, counted on).
    pub(crate) fn point_record(
        &self,
        id: u64,
        point: [f32; 3],
        color: [u8; 3],
        track: &[TrackElement],
        next2d: &mut [u32],
        buf: &mut Vec<u8>,
    ) {
        let world = Vector3::new(point[0] as f64, point[1] as f64, point[2] as f64);
        let mut err = 0.0;
        for e in track {
            let im = &self.images[e.view as usize];
            let c = im.camera.rotation() * world + im.camera.translation();
            let u = im.camera.k * c;
            let (ux, uy) = self.file_px(e.view as usize, (u.x / u.z, u.y / u.z));
            let (x, y) = self.track_px(e);
            err += ((ux - x).powi(2) + (uy - y).powi(2)).sqrt();
        }
        err /= track.len().max(1) as f64;
        buf.extend_from_slice(&id.to_le_bytes());
        for c in [world.x, world.y, world.z] {
            buf.extend_from_slice(&c.to_le_bytes());
        }
        buf.extend_from_slice(&color);
        buf.extend_from_slice(&err.to_le_bytes());
        buf.extend_from_slice(&(track.len() as u64).to_le_bytes());
        for e in track {
            let j = e.view as usize;
            buf.extend_from_slice(&((j + 1) as u32).to_le_bytes());
            buf.extend_from_slice(&next2d[j].to_le_bytes());
            next2d[j] += 1;
        }
    }

    /// The error for a point whose track names an image the model does not have.
    pub(crate) fn check_track(&self, root: &Path, p: usize, track: &[TrackElement]) -> Result<()> {
        match track.iter().find(|e| e.view as usize >= self.images.len()) {
            Some(e) => Err(model_err(
                root,
                format!("point {p} names view {} but there are {} images", e.view, self.images.len()),
            )),
            None => Ok(()),
        }
    }
}

/// Write `cloud` (fused with tracks, [`crate::fusion::fuse_with_tracks`]) as a COLMAP sparse
/// model of `images` (one per fusion view, in the views' order) into `dir`.
pub fn write_sparse_model(
    dir: impl AsRef<Path>,
    images: &[SparseImage],
    cloud: &FusedCloud,
    opts: &SparseModelOptions,
) -> Result<SparseModel> {
    opts.validate()?;
    let root = dir.as_ref().to_path_buf();
    let tracks = cloud.tracks.as_ref().ok_or_else(|| {
        model_err(&root, "the fused cloud has no tracks; fuse with fuse_with_tracks to write a sparse model")
    })?;
    if tracks.len() != cloud.len() {
        return Err(model_err(&root, format!("{} tracks for {} points", tracks.len(), cloud.len())));
    }
    let model = ModelImages::check(&root, images.to_vec())?;
    let keep = subsample_indices(cloud.len(), opts.max_points);
    for &p in &keep {
        model.check_track(&root, p, tracks.get(p))?;
    }
    std::fs::create_dir_all(&root).map_err(|e| Error::io(&root, e))?;

    // points2D of every image: (x, y, point3D id), in point order.
    let mut points2d: Vec<Vec<(f64, f64, u64)>> = vec![Vec::new(); images.len()];
    let mut observations = 0usize;
    for (n, &p) in keep.iter().enumerate() {
        for e in tracks.get(p) {
            let (x, y) = model.track_px(e);
            points2d[e.view as usize].push((x, y, n as u64 + 1));
            observations += 1;
        }
    }

    let cameras_path = root.join("cameras.bin");
    model.write_cameras(&cameras_path)?;

    let images_path = root.join("images.bin");
    write_atomically(&images_path, |w| {
        w.write_all(&(images.len() as u64).to_le_bytes())?;
        let mut buf = Vec::new();
        for (i, pixels) in points2d.iter().enumerate() {
            buf.clear();
            model.image_header(i, pixels.len() as u64, &mut buf);
            for &(x, y, id) in pixels {
                buf.extend_from_slice(&x.to_le_bytes());
                buf.extend_from_slice(&y.to_le_bytes());
                buf.extend_from_slice(&id.to_le_bytes());
            }
            w.write_all(&buf)?;
        }
        Ok(())
    })?;

    // points3D.bin: track element k of image j is that image's next points2D entry (point order).
    let points_path = root.join("points3D.bin");
    let mut next2d = vec![0u32; images.len()];
    write_atomically(&points_path, |w| {
        w.write_all(&(keep.len() as u64).to_le_bytes())?;
        let mut buf = Vec::new();
        for (n, &p) in keep.iter().enumerate() {
            buf.clear();
            model.point_record(
                n as u64 + 1,
                cloud.points[p],
                cloud.colors[p],
                tracks.get(p),
                &mut next2d,
                &mut buf,
            );
            w.write_all(&buf)?;
        }
        Ok(())
    })?;

    let ply_path = root.join("points3D.ply");
    let pick = |v: &[[f32; 3]]| keep.iter().map(|&p| v[p]).collect::<Vec<_>>();
    let colors: Vec<[u8; 3]> = keep.iter().map(|&p| cloud.colors[p]).collect();
    write_ply_points(
        &ply_path,
        &pick(&cloud.points),
        &pick(&cloud.normals),
        &colors,
        PlyFormat::BinaryLittleEndian,
    )?;

    let model = SparseModel {
        root,
        num_images: images.len(),
        num_points: keep.len(),
        num_observations: observations,
        bytes: 0,
    };
    model.counted(cloud.len())
}

impl SparseModel {
    /// The model with its files' total size, logged (`of`: the points of the cloud).
    pub(crate) fn counted(mut self, of: usize) -> Result<Self> {
        self.bytes = 0;
        for name in ["cameras.bin", "images.bin", "points3D.bin", "points3D.ply"] {
            let p = self.root.join(name);
            self.bytes += std::fs::metadata(&p).map_err(|e| Error::io(&p, e))?.len();
        }
        tracing::info!(
            root = %self.root.display(),
            points = self.num_points,
            of,
            observations = self.num_observations,
            bytes = self.bytes,
            "COLMAP sparse model written"
        );
        Ok(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subsample_is_even_and_exact() {
        assert_eq!(subsample_indices(5, None), vec![0, 1, 2, 3, 4]);
        assert_eq!(subsample_indices(5, Some(9)), vec![0, 1, 2, 3, 4]);
        assert_eq!(subsample_indices(10, Some(4)), vec![0, 2, 5, 7]);
        let s = subsample_indices(1_000_003, Some(1000));
        assert_eq!(s.len(), 1000);
        assert!(s.windows(2).all(|w| w[0] < w[1]));
    }

    #[test]
    fn zero_budget_is_a_named_error() {
        let e = SparseModelOptions { max_points: Some(0) }.validate().unwrap_err();
        assert!(e.to_string().contains("--sparse-max-points"), "{e}");
    }
}
