//! A COLMAP (3.8) dense workspace from our depth maps, so that `colmap stereo_fusion` can fuse the
//! same depth maps as a peer:
//!
//! ```text
//! DIR/images/NAME                          RGB image of each view (PNG)
//! DIR/sparse/{cameras,images,points3D}.bin PINHOLE cameras, poses, and sparse points
//! DIR/stereo/depth_maps/NAME.geometric.bin
//! DIR/stereo/normal_maps/NAME.geometric.bin
//! DIR/stereo/consistency_graphs/           (empty)
//! DIR/stereo/fusion.cfg                    one image name a line
//! DIR/stereo/patch-match.cfg               per image: its name, then its source names
//! DIR/fused.ply, DIR/fused.ply.vis         the fused cloud and which images saw each point
//!                                          ([`write_fused_with_visibility`])
//! ```
//!
//! Images keep their own names ([`ColmapWorkspaceOptions::image_names`], e.g. `00000003.jpg`), as
//! `colmap image_undistorter` keeps them: a `.jpg`/`.jpeg` name holds a JPEG (quality 95), any
//! other a PNG (COLMAP reads images by their content, not their extension).
//!
//! `fused.ply.vis` is COLMAP's visibility file, what `colmap delaunay_mesher --input_type dense`
//! reads beside `fused.ply`: little-endian `uint64` point count, then per point a `uint32` count
//! and that many `uint32` image indices (0-based positions in `sparse/images.bin`, here the view
//! order). `colmap poisson_mesher` needs `fused.ply` only (it uses the normals).
//!
//! Array files (`.bin` depth and normal maps) are COLMAP's `mvs::Mat<float>` format: the ASCII
//! header `width&height&channels&`, directly followed by `width*height*channels` float32
//! little-endian values, element `(row, col, channel)` at index `channel*width*height + row*width +
//! col` (each channel a row-major plane, channels one after another; read with numpy as
//! `reshape((width, height, channels), order="F")`). Depth is z in the camera frame, 0 where there
//! is none; normals are unit vectors in the camera frame (`R n_world`), facing the camera.
//!
//! COLMAP 3.8's fusion chooses the views it checks from each image by counting the sparse points
//! that images share (`Model::GetMaxOverlappingImages`), so an empty `points3D.bin` would fuse
//! nothing. The writer therefore makes sparse points from the depth maps themselves: a grid of about
//! [`ColmapWorkspaceOptions::sparse_points_per_view`] pixels per view, each back-projected and
//! tracked in every view whose depth at its projection agrees within 1 %.
//!
//! Pixel convention: COLMAP's fusion back-projects pixel `(col, row)` as the image point
//! `(col, row)` with the workspace K, which is our convention too, so K is written unchanged.
//! COLMAP's PINHOLE model has no skew: a camera with skew is refused.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::fusion::geometry::nearest_pixel;
use crate::fusion::{prepare_views, resolve_others, FusedCloud, FusionView, PreparedView, TrackElement};
use crate::geometry::camera::Camera;
use crate::io::ply::{write_atomically, write_ply, PlyFormat};

/// How to write the workspace.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapWorkspaceOptions {
    /// Probability filter applied to the depth maps written (the rule of
    /// [`crate::fusion::GipumaOptions::prob_thresholds`]); empty: depth maps as given.
    pub prob_thresholds: Vec<f32>,
    /// Source views of each view for `patch-match.cfg` (default: all other views).
    pub pairs: Option<Vec<Vec<usize>>>,
    /// About how many sparse points to make per view (at least one per view with depth).
    pub sparse_points_per_view: usize,
    /// Image name of each view in the workspace (the input images' own names, e.g.
    /// `00000003.jpg`); `None`: [`colmap_image_name`] of the view names.
    pub image_names: Option<Vec<String>>,
}

impl Default for ColmapWorkspaceOptions {
    fn default() -> Self {
        Self { prob_thresholds: Vec::new(), pairs: None, sparse_points_per_view: 1000, image_names: None }
    }
}

/// What was written.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapWorkspace {
    pub root: PathBuf,
    /// COLMAP image name of each view, in view order (see [`colmap_image_name`]).
    pub image_names: Vec<String>,
    pub num_sparse_points: usize,
}

/// A COLMAP array file's content.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapArray {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    /// `channel * width * height + row * width + col`.
    pub data: Vec<f32>,
}

impl ColmapArray {
    pub fn get(&self, row: usize, col: usize, channel: usize) -> f32 {
        self.data[channel * self.width * self.height + row * self.width + col]
    }
}

/// The image name a view gets in the workspace: the view name with path separators replaced by
/// `_` and a known image extension replaced by `.png` (`.png` is appended otherwise).
pub fn colmap_image_name(view_name: &str) -> String {
    let flat: String = view_name.chars().map(|c| if c == '/' || c == '\\' { '_' } else { c }).collect();
    let lower = flat.to_ascii_lowercase();
    let stem = [".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp"]
        .iter()
        .find(|ext| lower.ends_with(*ext) && lower.len() > ext.len())
        .map(|ext| &flat[..flat.len() - ext.len()])
        .unwrap_or(&flat);
    format!("{stem}.png")
}

/// Write a COLMAP array file (`data` in COLMAP order, see the module documentation).
pub fn write_colmap_array(
    path: impl AsRef<Path>,
    width: usize,
    height: usize,
    channels: usize,
    data: &[f32],
) -> Result<()> {
    let path = path.as_ref();
    if width == 0 || height == 0 || channels == 0 || data.len() != width * height * channels {
        return Err(Error::Output {
            path: path.to_path_buf(),
            msg: format!("array of {} values does not match {width}x{height}x{channels}", data.len()),
        });
    }
    write_atomically(path, |w| {
        write!(w, "{width}&{height}&{channels}&")?;
        let mut buf = Vec::with_capacity(width * 4);
        for chunk in data.chunks(width) {
            buf.clear();
            for v in chunk {
                buf.extend_from_slice(&v.to_le_bytes());
            }
            w.write_all(&buf)?;
        }
        Ok(())
    })
}

/// Read a COLMAP array file.
pub fn read_colmap_array(path: impl AsRef<Path>) -> Result<ColmapArray> {
    let path = path.as_ref();
    let bytes = crate::limits::read_file(path)?;
    let bad = |msg: String| Error::parse(path, 1, msg);
    let mut fields = [0usize; 3];
    let mut pos = 0;
    for (k, field) in fields.iter_mut().enumerate() {
        let end = bytes[pos..]
            .iter()
            .take(24)
            .position(|&b| b == b'&')
            .ok_or_else(|| bad(format!("header field {} is not terminated by `&`", k + 1)))?;
        let text = std::str::from_utf8(&bytes[pos..pos + end]).unwrap_or("");
        *field =
            text.trim().parse().map_err(|_| bad(format!("header field {} `{text}` is not a size", k + 1)))?;
        pos += end + 1;
    }
    let [width, height, channels] = fields;
    let n = width
        .checked_mul(height)
        .and_then(|v| v.checked_mul(channels))
        .ok_or_else(|| bad("size overflows".into()))?;
    if bytes.len() - pos != n * 4 {
        return Err(bad(format!(
            "{width}x{height}x{channels} needs {} data bytes, file has {}",
            n * 4,
            bytes.len() - pos
        )));
    }
    let mut data = crate::limits::try_with_capacity(n, || {
        format!("reading {} ({width}x{height}x{channels})", path.display())
    })?;
    data.extend(bytes[pos..].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])));
    Ok(ColmapArray { width, height, channels, data })
}

/// One sparse point before ids are assigned: position, colour and `(view, u, v)` observations.
struct SparsePoint {
    xyz: [f64; 3],
    rgb: [u8; 3],
    track: Vec<(usize, f64, f64)>,
}

fn sparse_points_of_view(r: usize, views: &[PreparedView<'_>], per_view: usize) -> Vec<SparsePoint> {
    let v = &views[r];
    let step = ((v.width * v.height) as f64 / per_view.max(1) as f64).sqrt().floor().max(1.0) as usize;
    let mut out = Vec::new();
    let mut y = step / 2;
    while y < v.height {
        let mut x = step / 2;
        while x < v.width {
            let idx = y * v.width + x;
            let d = v.depth[idx];
            if d > 0.0 {
                let p = v.geom.back_project(x as f64, y as f64, d as f64);
                let mut track = vec![(r, x as f64, y as f64)];
                for (j, o) in views.iter().enumerate() {
                    if j == r {
                        continue;
                    }
                    let (u, vv, dp) = o.geom.project(&p);
                    if dp <= 0.0 {
                        continue;
                    }
                    if let Some((qx, qy)) = nearest_pixel(u, vv, o.width, o.height) {
                        let dj = o.depth[qy * o.width + qx] as f64;
                        if dj > 0.0 && ((dj - dp) / dp).abs() < 0.01 {
                            track.push((j, u, vv));
                        }
                    }
                }
                if track.len() >= 2 {
                    out.push(SparsePoint { xyz: p, rgb: v.color(idx), track });
                }
            }
            x += step;
        }
        y += step;
    }
    out
}

/// The camera's rotation, checked to be one.
pub(crate) fn rotation_of_camera(i: usize, name: &str, camera: &Camera) -> Result<Rotation3<f64>> {
    let r: Matrix3<f64> = camera.rotation();
    let det = r.determinant();
    let ortho = (r.transpose() * r - Matrix3::identity()).norm();
    if !(det > 0.0 && ortho < 1e-3) {
        return Err(Error::Fusion(format!(
            "view {i} ({name}): extrinsic rotation is not a rotation (det {det:.6}, |R^T R - I| = {ortho:.2e})"
        )));
    }
    Ok(Rotation3::from_matrix(&r))
}

/// K must be of COLMAP's PINHOLE form. PINHOLE has no skew; a skew that moves no pixel of an
/// image `height` rows high by more than 0.01 px (DTU's cams carry about 1e-4 px) is dropped,
/// anything larger is an error.
pub(crate) fn pinhole_check(i: usize, name: &str, camera: &Camera, height: usize) -> Result<()> {
    let k = &camera.k;
    let skew_px = k[(0, 1)].abs() * height as f64 / k[(1, 1)].abs().max(f64::MIN_POSITIVE);
    if skew_px > 0.01 || k[(1, 0)] != 0.0 || k[(2, 0)] != 0.0 || k[(2, 1)] != 0.0 || k[(2, 2)] != 1.0 {
        return Err(Error::Fusion(format!(
            "view {i} ({name}): K is not of the PINHOLE form [[fx,0,cx],[0,fy,cy],[0,0,1]]"
        )));
    }
    Ok(())
}

/// Checks workspace image names: one per view, unique, relative file names without `..`.
fn check_image_names(names: &[String], views: usize) -> Result<()> {
    if names.len() != views {
        return Err(Error::Fusion(format!(
            "{} image names for {views} views (need one per view)",
            names.len()
        )));
    }
    for n in names {
        let p = Path::new(n);
        let bad = n.is_empty()
            || n.contains('\0')
            || p.is_absolute()
            || p.components().any(|c| !matches!(c, std::path::Component::Normal(_)));
        if bad {
            return Err(Error::Fusion(format!(
                "image name {n:?} is not a relative file name inside the workspace's images/ folder"
            )));
        }
    }
    // Names that differ only in letter case are one file on a case-insensitive file system.
    let mut sorted: Vec<(String, &String)> = names.iter().map(|n| (n.to_lowercase(), n)).collect();
    sorted.sort();
    if let Some(w) = sorted.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(Error::Fusion(format!(
            "two views map to the COLMAP image name {} ({}): one would replace the other (letter case aside, \
             as on a case-insensitive file system); rename one image",
            w[0].1, w[1].1
        )));
    }
    Ok(())
}

/// Writes RGB `colors` (`w x h`) to `path`, JPEG for a `.jpg`/`.jpeg` name, PNG otherwise.
fn write_image(path: &Path, colors: &[u8], w: usize, h: usize) -> Result<()> {
    use image::ImageEncoder;
    let lower = path.to_string_lossy().to_ascii_lowercase();
    let jpeg = lower.ends_with(".jpg") || lower.ends_with(".jpeg");
    crate::io::atomic::write_atomic(path, |f| {
        if jpeg {
            image::codecs::jpeg::JpegEncoder::new_with_quality(f, 95).write_image(
                colors,
                w as u32,
                h as u32,
                image::ExtendedColorType::Rgb8,
            )
        } else {
            image::codecs::png::PngEncoder::new(f).write_image(
                colors,
                w as u32,
                h as u32,
                image::ExtendedColorType::Rgb8,
            )
        }
        .map_err(|e| out_err(path, e))
    })
}

/// Write `cloud` as `root/fused.ply` with `root/fused.ply.vis` (see the module documentation);
/// the cloud must have been fused with tracks ([`crate::fusion::fuse_with_tracks`]) from the
/// views of the workspace, in their order. Returns the two paths.
pub fn write_fused_with_visibility(
    root: impl AsRef<Path>,
    cloud: &FusedCloud,
    num_images: usize,
    format: PlyFormat,
) -> Result<(PathBuf, PathBuf)> {
    let root = root.as_ref();
    let ply = root.join("fused.ply");
    let vis = root.join("fused.ply.vis");
    let tracks = cloud.tracks.as_ref().ok_or_else(|| Error::Output {
        path: vis.clone(),
        msg: "the fused cloud has no tracks; fuse with fuse_with_tracks to write fused.ply.vis".into(),
    })?;
    if tracks.len() != cloud.len() {
        return Err(out_err(&vis, format!("{} tracks for {} points", tracks.len(), cloud.len())));
    }
    if let Some(e) = tracks.elements.iter().find(|e| e.view as usize >= num_images) {
        return Err(out_err(
            &vis,
            format!("a track names view {} of a {num_images}-image workspace", e.view),
        ));
    }
    fs::create_dir_all(root).map_err(|e| Error::io(root, e))?;
    write_ply(&ply, cloud, format)?;
    write_atomically(&vis, |w| {
        w.write_all(&(tracks.len() as u64).to_le_bytes())?;
        let (mut seen, mut buf) = (Vec::new(), Vec::new());
        for i in 0..tracks.len() {
            buf.clear();
            visibility_record(tracks.get(i), &mut seen, &mut buf);
            w.write_all(&buf)?;
        }
        Ok(())
    })?;
    Ok((ply, vis))
}

/// A point's record of `fused.ply.vis`: the count and the distinct views of its track, in track
/// order (`seen`: scratch).
pub(crate) fn visibility_record(track: &[TrackElement], seen: &mut Vec<u32>, buf: &mut Vec<u8>) {
    seen.clear();
    for e in track {
        if !seen.contains(&e.view) {
            seen.push(e.view);
        }
    }
    buf.extend_from_slice(&(seen.len() as u32).to_le_bytes());
    for v in seen.iter() {
        buf.extend_from_slice(&v.to_le_bytes());
    }
}

/// Reads a `fused.ply.vis` file: per point, its image indices.
pub fn read_visibility(path: impl AsRef<Path>) -> Result<Vec<Vec<u32>>> {
    let path = path.as_ref();
    let bytes = crate::limits::read_file(path)?;
    let bad = |msg: String| Error::parse(path, 1, msg);
    let mut pos = 0usize;
    let mut take = |n: usize| -> Result<&[u8]> {
        let s = bytes.get(pos..pos + n).ok_or_else(|| bad(format!("file ends at byte {pos}")))?;
        pos += n;
        Ok(s)
    };
    let count = u64::from_le_bytes(take(8)?.try_into().unwrap_or([0; 8])) as usize;
    let mut out = Vec::with_capacity(count.min(1 << 24));
    for _ in 0..count {
        let n = u32::from_le_bytes(take(4)?.try_into().unwrap_or([0; 4])) as usize;
        let mut v = Vec::with_capacity(n.min(1 << 16));
        for _ in 0..n {
            v.push(u32::from_le_bytes(take(4)?.try_into().unwrap_or([0; 4])));
        }
        out.push(v);
    }
    if pos != bytes.len() {
        return Err(bad(format!("{} bytes after the last point", bytes.len() - pos)));
    }
    Ok(out)
}

fn out_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Output { path: path.to_path_buf(), msg: e.to_string() }
}

fn write_bin(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomically(path, |w| w.write_all(bytes))
}

/// The files of the workspace under `dir` named after each of `image_names` (its image, depth
/// map and normal map), for the check of the outputs before any work.
pub fn workspace_view_files(dir: &Path, image_names: &[String]) -> Vec<PathBuf> {
    image_names
        .iter()
        .flat_map(|n| {
            [
                dir.join("images").join(n),
                dir.join("stereo/depth_maps").join(format!("{n}.geometric.bin")),
                dir.join("stereo/normal_maps").join(format!("{n}.geometric.bin")),
            ]
        })
        .collect()
}

/// Write a COLMAP 3.8 dense workspace of `views` under `dir` (see the module documentation).
pub fn write_colmap_workspace(
    dir: impl AsRef<Path>,
    views: &[FusionView],
    opts: &ColmapWorkspaceOptions,
) -> Result<ColmapWorkspace> {
    let root = dir.as_ref().to_path_buf();
    let prepared = prepare_views(views, &opts.prob_thresholds, true)?;
    let sources = resolve_others(views.len(), opts.pairs.as_deref())?;
    let names: Vec<String> = match &opts.image_names {
        Some(n) => n.clone(),
        None => views.iter().map(|v| colmap_image_name(&v.name)).collect(),
    };
    check_image_names(&names, views.len())?;
    let mut rotations = Vec::with_capacity(views.len());
    for (i, v) in views.iter().enumerate() {
        let (_, h) = v.depth.dim();
        pinhole_check(i, &v.name, &v.camera, h)?;
        rotations.push(rotation_of_camera(i, &v.name, &v.camera)?);
    }

    let images_dir = root.join("images");
    let sparse_dir = root.join("sparse");
    let stereo_dir = root.join("stereo");
    for d in [
        &images_dir,
        &sparse_dir,
        &stereo_dir.join("depth_maps"),
        &stereo_dir.join("normal_maps"),
        &stereo_dir.join("consistency_graphs"),
    ] {
        fs::create_dir_all(d).map_err(|e| Error::io(d, e))?;
    }

    // Images, depth maps and normal maps, views in parallel.
    prepared.par_iter().enumerate().try_for_each(|(i, p)| -> Result<()> {
        let (w, h) = (p.width, p.height);
        let name = &names[i];
        for d in [images_dir.clone(), stereo_dir.join("depth_maps"), stereo_dir.join("normal_maps")] {
            if let Some(parent) = d.join(name).parent() {
                fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
            }
        }
        write_image(&images_dir.join(name), &p.colors, w, h)?;

        write_colmap_array(
            stereo_dir.join("depth_maps").join(format!("{name}.geometric.bin")),
            w,
            h,
            1,
            &p.depth,
        )?;
        let r = rotations[i].matrix();
        let plane = w * h;
        let mut nm = crate::limits::try_filled(plane * 3, 0.0f32, || {
            format!("the COLMAP normal map of {name} ({w}x{h}, camera frame)")
        })?;
        for idx in 0..plane {
            let n = p.normal(idx);
            let c = r * Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
            nm[idx] = c.x as f32;
            nm[plane + idx] = c.y as f32;
            nm[2 * plane + idx] = c.z as f32;
        }
        write_colmap_array(stereo_dir.join("normal_maps").join(format!("{name}.geometric.bin")), w, h, 3, &nm)
    })?;

    // Sparse points from the depth maps (computed in parallel, numbered in view order).
    let per_view: Vec<Vec<SparsePoint>> = (0..prepared.len())
        .into_par_iter()
        .map(|r| sparse_points_of_view(r, &prepared, opts.sparse_points_per_view))
        .collect();
    let mut points2d: Vec<Vec<(f64, f64, u64)>> = vec![Vec::new(); views.len()];
    let mut p3d = Vec::new();
    let mut next_id = 1u64;
    let mut tracks_total = 0usize;
    for pts in &per_view {
        for sp in pts {
            let id = next_id;
            next_id += 1;
            let mut track = Vec::with_capacity(sp.track.len());
            for &(j, u, v) in &sp.track {
                let idx = points2d[j].len() as u32;
                points2d[j].push((u, v, id));
                track.push(((j + 1) as u32, idx));
            }
            tracks_total += track.len();
            p3d.push((id, sp, track));
        }
    }

    // cameras.bin: one PINHOLE camera per image.
    let mut buf = Vec::new();
    buf.extend_from_slice(&(views.len() as u64).to_le_bytes());
    for (i, p) in prepared.iter().enumerate() {
        let k = &views[i].camera.k;
        buf.extend_from_slice(&((i + 1) as u32).to_le_bytes());
        buf.extend_from_slice(&1i32.to_le_bytes()); // PINHOLE
        buf.extend_from_slice(&(p.width as u64).to_le_bytes());
        buf.extend_from_slice(&(p.height as u64).to_le_bytes());
        for v in [k[(0, 0)], k[(1, 1)], k[(0, 2)], k[(1, 2)]] {
            buf.extend_from_slice(&v.to_le_bytes());
        }
    }
    write_bin(&sparse_dir.join("cameras.bin"), &buf)?;

    // images.bin.
    let mut buf = Vec::new();
    buf.extend_from_slice(&(views.len() as u64).to_le_bytes());
    for (i, v) in views.iter().enumerate() {
        let q = UnitQuaternion::from_rotation_matrix(&rotations[i]);
        let t = v.camera.translation();
        buf.extend_from_slice(&((i + 1) as u32).to_le_bytes());
        for c in [q.w, q.i, q.j, q.k, t.x, t.y, t.z] {
            buf.extend_from_slice(&c.to_le_bytes());
        }
        buf.extend_from_slice(&((i + 1) as u32).to_le_bytes());
        buf.extend_from_slice(names[i].as_bytes());
        buf.push(0);
        buf.extend_from_slice(&(points2d[i].len() as u64).to_le_bytes());
        for &(x, y, id) in &points2d[i] {
            buf.extend_from_slice(&x.to_le_bytes());
            buf.extend_from_slice(&y.to_le_bytes());
            buf.extend_from_slice(&id.to_le_bytes());
        }
    }
    write_bin(&sparse_dir.join("images.bin"), &buf)?;

    // points3D.bin.
    let mut buf = Vec::with_capacity(p3d.len() * 64 + tracks_total * 8 + 8);
    buf.extend_from_slice(&(p3d.len() as u64).to_le_bytes());
    for (id, sp, track) in &p3d {
        buf.extend_from_slice(&id.to_le_bytes());
        for c in sp.xyz {
            buf.extend_from_slice(&c.to_le_bytes());
        }
        buf.extend_from_slice(&sp.rgb);
        buf.extend_from_slice(&0.5f64.to_le_bytes()); // reprojection error (unknown)
        buf.extend_from_slice(&(track.len() as u64).to_le_bytes());
        for &(image_id, idx) in track {
            buf.extend_from_slice(&image_id.to_le_bytes());
            buf.extend_from_slice(&idx.to_le_bytes());
        }
    }
    write_bin(&sparse_dir.join("points3D.bin"), &buf)?;

    // fusion.cfg and patch-match.cfg.
    let mut fusion_cfg = String::new();
    let mut pm_cfg = String::new();
    for (i, name) in names.iter().enumerate() {
        fusion_cfg.push_str(name);
        fusion_cfg.push('\n');
        pm_cfg.push_str(name);
        pm_cfg.push('\n');
        let src: Vec<&str> = sources[i].iter().map(|&j| names[j].as_str()).collect();
        pm_cfg.push_str(&src.join(", "));
        pm_cfg.push('\n');
    }
    write_bin(&stereo_dir.join("fusion.cfg"), fusion_cfg.as_bytes())?;
    write_bin(&stereo_dir.join("patch-match.cfg"), pm_cfg.as_bytes())?;

    tracing::info!(
        root = %root.display(),
        images = views.len(),
        sparse_points = p3d.len(),
        "COLMAP workspace written"
    );
    Ok(ColmapWorkspace { root, image_names: names, num_sparse_points: p3d.len() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_names() {
        assert_eq!(colmap_image_name("00000003"), "00000003.png");
        assert_eq!(colmap_image_name("00000003.jpg"), "00000003.png");
        assert_eq!(colmap_image_name("scan1/rect_001.PNG"), "scan1_rect_001.png");
        assert_eq!(colmap_image_name(".png"), ".png.png");
    }

    #[test]
    fn array_round_trip_and_layout() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.bin");
        // 3 wide, 2 high, 2 channels: value = 100*c + 10*row + col.
        let mut data = vec![0.0f32; 12];
        for c in 0..2 {
            for row in 0..2 {
                for col in 0..3 {
                    data[c * 6 + row * 3 + col] = (100 * c + 10 * row + col) as f32;
                }
            }
        }
        write_colmap_array(&path, 3, 2, 2, &data).unwrap();
        let bytes = fs::read(&path).unwrap();
        assert!(bytes.starts_with(b"3&2&2&"));
        assert_eq!(bytes.len(), 6 + 12 * 4);
        // Second float of the data: row 0, col 1, channel 0.
        assert_eq!(f32::from_le_bytes(bytes[10..14].try_into().unwrap()), 1.0);
        let a = read_colmap_array(&path).unwrap();
        assert_eq!((a.width, a.height, a.channels), (3, 2, 2));
        assert_eq!(a.get(1, 2, 1), 112.0);
        assert!(write_colmap_array(&path, 3, 2, 1, &data).is_err());
    }
}
