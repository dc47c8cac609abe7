//! A located COLMAP model as a [`Scene`]: views in image-name order, their cameras (undistorted
//! where the lens distorts), depth ranges from the sparse points, sources by the MVSNet score.

use std::collections::{HashMap, HashSet};
use std::path::Path;
use std::sync::Arc;

use super::undistort::{LensCamera, UndistortOptions, Undistortion};
use nalgebra::Vector3;

use super::{locate, ColmapCamera, ColmapImage, ColmapLayout, ColmapModel, ModelFormat};
use crate::error::{Error, Result};
use crate::geometry::camera::{check_camera, Camera};
use crate::io::images::image_size;
use crate::scene::view_selection::{
    frustum_depth_ranges, pairs_from_cameras, pairs_from_points, range_from_depths,
};
use crate::scene::{unique_view_names, Scene, SceneOptions, View};

/// Opens a COLMAP scene at `path` (see [`locate`] for the layouts).
pub fn open(path: &Path, opts: &SceneOptions) -> Result<Scene> {
    let layout = locate(path, opts.image_dir.as_deref()).ok_or_else(|| {
        Error::Scene(format!(
            "{}: no COLMAP model found (expected cameras/images/points3D .bin or .txt here, in sparse/, sparse/0/ or dense/0/sparse/)",
            path.display()
        ))
    })?;
    tracing::info!(model = %layout.model_dir.display(), images = %layout.image_dir.display(), "COLMAP model");
    if !layout.image_dir.is_dir() {
        return Err(Error::Scene(format!(
            "{}: the image folder of the COLMAP model {} does not exist; put the images there (COLMAP's --image_path), \
             or set SceneOptions::image_dir",
            layout.image_dir.display(),
            layout.model_dir.display()
        )));
    }
    let model = ColmapModel::read_format(&layout.model_dir, layout.format)?;
    scene_from_model(&model, &layout, path, opts)
}

/// Builds the scene of a model read from `layout`: views in image-name order, depth ranges from the
/// sparse points, sources by the MVSNet score (or by camera geometry without points).
pub fn scene_from_model(
    model: &ColmapModel,
    layout: &ColmapLayout,
    root: &Path,
    opts: &SceneOptions,
) -> Result<Scene> {
    opts.validate()?;
    let ext = match layout.format {
        ModelFormat::Binary => "bin",
        ModelFormat::Text => "txt",
    };
    let cameras_path = layout.model_dir.join(format!("cameras.{ext}"));
    let images_path = layout.model_dir.join(format!("images.{ext}"));
    if model.images.is_empty() {
        return Err(Error::Scene(format!("{}: the model has no registered image", images_path.display())));
    }
    let mut images: Vec<&ColmapImage> = model.images.values().collect();
    images.sort_by(|a, b| a.name.cmp(&b.name));
    // Two registrations of one file would be two views of one photograph with their own poses.
    if let Some(w) = images.windows(2).find(|w| w[0].name == w[1].name) {
        return Err(Error::Scene(format!(
            "{}: images {} and {} are both named {:?}: one file registered twice; remove one of them from the model \
             (`colmap image_deleter`) or give each image its own file",
            images_path.display(),
            w[0].id,
            w[1].id,
            w[0].name
        )));
    }
    let names = unique_view_names(images.iter().map(|im| im.name.as_str()));

    let mut views = Vec::with_capacity(images.len());
    // One undistortion per camera and image size, shared by its views.
    let mut lenses: HashMap<(u32, u32, u32), Arc<Undistortion>> = HashMap::new();
    for (index, im) in images.iter().enumerate() {
        let cam = &model.cameras[&im.camera_id];
        let image_path = layout.image_dir.join(&im.name);
        if !image_path.is_file() {
            return Err(Error::Scene(format!(
                "{}: image {} ({}) is missing: expected {}; put the model's images in {} or remove the image from the \
                 model (`colmap image_deleter`)",
                images_path.display(),
                im.id,
                im.name,
                image_path.display(),
                layout.image_dir.display()
            )));
        }
        let qnorm = im.qvec.iter().map(|q| q * q).sum::<f64>().sqrt();
        if !(qnorm.is_finite() && qnorm > 1e-9) {
            return Err(Error::Scene(format!(
                "{}: image {} ({}) has the rotation quaternion {:?}, which is not a rotation (it must be finite and non-zero)",
                images_path.display(),
                im.id,
                im.name,
                im.qvec
            )));
        }
        let (width, height) = image_size(&image_path)?;
        let (k, undistortion, width, height) = match cam.pinhole_k() {
            Some(k) => (k, None, width, height),
            None => {
                let key = (cam.id, width, height);
                let u = match lenses.get(&key) {
                    Some(u) => u.clone(),
                    None => {
                        let u = Arc::new(undistortion_of(
                            cam,
                            &cameras_path,
                            &image_path,
                            (width, height),
                            layout,
                        )?);
                        lenses.insert(key, u.clone());
                        u
                    }
                };
                let t = u.target;
                crate::io::images::check_undistorted_pixels(
                    &image_path,
                    (width, height),
                    (t.width, t.height),
                )?;
                (t.k(), Some(u), t.width, t.height)
            }
        };
        let mut camera = Camera::new(k, im.extrinsic());
        check_camera(&mut camera).map_err(|msg| {
            Error::Scene(format!(
                "{}: image {} ({}) with camera {} of {}: {msg}",
                images_path.display(),
                im.id,
                im.name,
                cam.id,
                cameras_path.display()
            ))
        })?;
        if undistortion.is_none() {
            if let Some((sx, sy)) = size_scale(&image_path, (width, height), cam)? {
                camera = camera.scaled(sx, sy);
            }
        }
        views.push(View {
            index,
            name: names[index].clone(),
            image_path,
            camera,
            width,
            height,
            depth: None,
            undistortion,
            mask: None,
        });
    }

    let index_of: HashMap<u32, usize> = images.iter().enumerate().map(|(i, im)| (im.id, i)).collect();
    let points: Vec<(Vector3<f64>, Vec<usize>)> = model
        .points
        .values()
        .map(|p| {
            let mut seen = HashSet::new();
            let track = p
                .track
                .iter()
                .filter_map(|e| index_of.get(&e.image_id).copied())
                .filter(|&v| seen.insert(v))
                .collect();
            (Vector3::from(p.xyz), track)
        })
        .collect();

    let pairs = if points.is_empty() {
        tracing::warn!(
            "{}: the model has no sparse points; depth ranges come from the overlap of the view frustums and source views \
             from the camera geometry (triangulate points with `colmap point_triangulator` for better ones)",
            layout.model_dir.display()
        );
        let ranges = frustum_depth_ranges(&views, opts.numdepth);
        for (v, r) in views.iter_mut().zip(ranges) {
            v.depth = r;
        }
        pairs_from_cameras(&views, None, &opts.selection, opts.max_sources)
    } else {
        let mut depths: Vec<Vec<f64>> = vec![Vec::new(); views.len()];
        for (x, track) in &points {
            for &v in track {
                let (_, _, z) = views[v].camera.project(x);
                if z.is_finite() && z > 0.0 {
                    depths[v].push(z);
                }
            }
        }
        for (v, d) in views.iter_mut().zip(depths) {
            let n = d.len();
            v.depth = range_from_depths(d, opts);
            if v.depth.is_none() {
                return Err(Error::Scene(format!(
                    "{}: image {} observes no sparse point in front of it, so its depth range cannot be computed; remove \
                     it from the model (`colmap image_deleter`) or re-triangulate (`colmap point_triangulator`)",
                    images_path.display(),
                    images[v.index].name
                )));
            }
            if n < 10 {
                tracing::warn!("image {}: depth range from only {n} sparse point(s)", images[v.index].name);
            }
        }
        let centres: Vec<Vector3<f64>> = views.iter().map(|v| v.camera.center()).collect();
        pairs_from_points(&centres, &points, &opts.selection, opts.max_sources)
    };
    for (v, p) in views.iter().zip(&pairs) {
        if p.is_empty() {
            tracing::warn!("image {}: no usable source view (it shares no sparse point with another image); it will be skipped", v.name);
        }
    }
    let inputs = ["cameras", "images", "points3D"]
        .iter()
        .map(|f| layout.model_dir.join(format!("{f}.{ext}")))
        .filter(|p| p.is_file())
        .collect();
    Ok(Scene { root: root.to_path_buf(), views, pairs, volume: None, inputs })
}

/// The scale from camera `cam`'s size to its image's `(width, height)`, `None` when they agree: an
/// image of another size (a resized copy) is warned about and the camera scaled to it; one of
/// another aspect ratio is an error.
fn size_scale(
    image_path: &Path,
    (width, height): (u32, u32),
    cam: &ColmapCamera,
) -> Result<Option<(f64, f64)>> {
    if (u64::from(width), u64::from(height)) == (cam.width, cam.height) {
        return Ok(None);
    }
    let (sx, sy) = (f64::from(width) / cam.width as f64, f64::from(height) / cam.height as f64);
    if (sx / sy - 1.0).abs() > 0.01 {
        return Err(Error::Scene(format!(
            "{}: is {width}x{height}, but camera {} of the model is {}x{} (another aspect ratio); use the images \
             the model was made from",
            image_path.display(),
            cam.id,
            cam.width,
            cam.height
        )));
    }
    tracing::warn!(
        "{}: is {width}x{height}, camera {} is {}x{}; intrinsics scaled to the image",
        image_path.display(),
        cam.id,
        cam.width,
        cam.height
    );
    Ok(Some((sx, sy)))
}

/// The undistortion of camera `cam` for its image `image_path` of `size`: the lens scaled to the
/// image (same aspect ratio as the camera, else an error) and COLMAP's pinhole view of it. Errors
/// name the camera, the model and what to do.
fn undistortion_of(
    cam: &ColmapCamera,
    cameras_path: &Path,
    image_path: &Path,
    size: (u32, u32),
    layout: &ColmapLayout,
) -> Result<Undistortion> {
    let fix = format!(
        "run `colmap image_undistorter --image_path {} --input_path {} --output_path DENSE` and open DENSE",
        layout.image_dir.display(),
        layout.model_dir.display()
    );
    let lens = LensCamera::from_colmap(cam).map_err(|why| {
        Error::Scene(format!(
            "{}: camera {} ({} {}x{}, parameters {:?}): {why}; fix the model, or {fix}",
            cameras_path.display(),
            cam.id,
            cam.model.name(),
            cam.width,
            cam.height,
            cam.params
        ))
    })?;
    let (width, height) = size;
    let lens = match size_scale(image_path, (width, height), cam)? {
        None => lens,
        Some(_) => lens.resized(width, height),
    };
    let target = lens.undistorted(&UndistortOptions::default()).map_err(|why| {
        Error::Scene(format!(
            "{}: camera {} ({} {}x{}) cannot be undistorted: {why}; fix its parameters, or {fix}",
            cameras_path.display(),
            cam.id,
            cam.model.name(),
            cam.width,
            cam.height
        ))
    })?;
    tracing::info!(
        camera = cam.id,
        model = cam.model.name(),
        "undistorted {}x{} -> PINHOLE {}x{} (fx {:.3}, fy {:.3}, cx {:.3}, cy {:.3})",
        lens.width,
        lens.height,
        target.width,
        target.height,
        target.fx,
        target.fy,
        target.cx,
        target.cy
    );
    Ok(Undistortion { source: lens, target })
}
