//! One depth map's inputs: the reference view and its best sources, loaded, resized and with
//! their cameras scaled to the network size.

use std::sync::Arc;
use std::time::Instant;

use ndarray::Array3;
use rayon::prelude::*;

use crate::engine::cascade::BaseRange;
use crate::engine::image_cache::{ImageCache, ImageKey};
use crate::engine::options::{EngineOptions, Resolution};
use crate::error::{Error, Result};
use crate::geometry::camera::Camera;
use crate::io::images::{network_size, pad_to_multiple, resize_rgb8};
use crate::scene::Scene;

/// The inputs of one depth map: view 0 is the reference.
#[derive(Debug, Clone)]
pub struct DepthProblem {
    /// `[3, H, W]` images in `[0, 1]` at the network size.
    pub images: Vec<Array3<f32>>,
    /// Cameras at the network size.
    pub cameras: Vec<Camera>,
    /// Base depth range of the reference view.
    pub range: BaseRange,
    /// Reference view index in the scene (for naming outputs).
    pub reference: usize,
    /// Scene indices of the views, reference first.
    pub view_indices: Vec<usize>,
    /// `(width, height)` of the image content when it was padded; outputs are cropped to it.
    pub content_size: Option<(usize, usize)>,
    /// The reference view's mask at the depth map's size (`[H, W]` of the content, `true`: no
    /// depth there); `None`: nothing masked. The images are not masked: the network sees them whole.
    pub mask: Option<ndarray::Array2<bool>>,
}

/// [`crate::engine::Engine::problem_cached`]: the problem of `reference`, taking the views' resized images from `cache` when it holds them and
/// keeping those it loads there (the views of neighbouring references overlap).
pub(crate) fn load_problem(
    options: &EngineOptions,
    scene: &Scene,
    reference: usize,
    cache: &mut ImageCache,
) -> Result<DepthProblem> {
    let view = scene
        .views
        .get(reference)
        .ok_or_else(|| Error::Scene(format!("view index {reference} is not in the scene")))?;
    let range = view.depth.ok_or_else(|| {
        Error::Scene(format!(
            "view {} has no depth range (its camera gave none); add a depth line to its cam file",
            view.name
        ))
    })?;
    let range = BaseRange::from(&range, options.numdepth, options.interval_scale)?;
    let sources: Vec<usize> = scene
        .pairs
        .get(reference)
        .map(|p| p.iter().map(|(i, _)| *i).take(options.views - 1).collect())
        .unwrap_or_default();
    if sources.is_empty() {
        return Err(Error::Scene(format!("view {} has no source views to match against", view.name)));
    }
    let mut indices = vec![reference];
    indices.extend(sources);
    let ref_view = &scene.views[reference];
    let (size, pad) = match options.resolution {
        Resolution::MaxSize(m) => (network_size(ref_view.width, ref_view.height, Some(m), None)?, false),
        Resolution::Exact(w, h) => {
            (network_size(ref_view.width, ref_view.height, None, Some((w, h)))?, false)
        }
        Resolution::Pad { max_size } => {
            let s = max_size
                .map(|m| (f64::from(m) / f64::from(ref_view.width.max(ref_view.height))).min(1.0))
                .unwrap_or(1.0);
            let w = ((f64::from(ref_view.width) * s).round() as u32).max(1);
            let h = ((f64::from(ref_view.height) * s).round() as u32).max(1);
            let ns = crate::io::images::NetworkSize {
                width: w,
                height: h,
                scale_x: f64::from(w) / f64::from(ref_view.width),
                scale_y: f64::from(h) / f64::from(ref_view.height),
            };
            (ns, true)
        }
    };
    let t_load = Instant::now();
    let key = |i: usize| ImageKey { view: i, width: size.width, height: size.height, pad };
    let (tw, th) = (size.width as usize, size.height as usize);
    // Per distinct view: a cached network input, else its decoded bytes (cached or read).
    let mut distinct: Vec<usize> = Vec::with_capacity(indices.len());
    for &i in &indices {
        if !distinct.contains(&i) {
            distinct.push(i);
        }
    }
    // A network input and the decoded image's (h0, w0).
    type Input = (Array3<f32>, (usize, usize));
    let hits: Vec<Option<Input>> = distinct.iter().map(|&i| cache.resized(&key(i))).collect();
    let decoded: Vec<Option<Arc<Array3<u8>>>> = distinct
        .iter()
        .zip(&hits)
        .map(|(&i, hit)| if hit.is_some() { None } else { cache.decoded(i) })
        .collect();
    let missing = hits.iter().filter(|h| h.is_none()).count();
    let fresh = hits.iter().zip(&decoded).filter(|(h, d)| h.is_none() && d.is_none()).count();
    // With the decoded bytes when they were decoded or taken from the cache now.
    type Loaded = (Input, Option<Arc<Array3<u8>>>);
    let loaded: Vec<Result<Loaded>> = distinct
        .par_iter()
        .zip(hits)
        .zip(decoded)
        .map(|((&i, hit), dec)| {
            if let Some(input) = hit {
                return Ok((input, None));
            }
            let rgb = match dec {
                Some(rgb) => rgb,
                None => Arc::new(scene.views[i].load_rgb8()?),
            };
            let (h0, w0, _) = rgb.dim();
            let of_view = |e| crate::limits::in_context(e, &format!("view {}", scene.views[i].name));
            let img = resize_rgb8(&rgb, th, tw).map_err(of_view)?;
            let img = if pad { pad_to_multiple(&img, 64).map_err(of_view)? } else { img };
            Ok(((img, (h0, w0)), Some(rgb)))
        })
        .collect();
    let mut got: Vec<(Array3<f32>, Camera)> = Vec::with_capacity(distinct.len());
    for (&i, r) in distinct.iter().zip(loaded) {
        let ((img, (h0, w0)), rgb) = r?;
        if let Some(rgb) = rgb {
            cache.insert(key(i), &img, &rgb);
        }
        let cam = scene.views[i].camera.scaled(tw as f64 / w0 as f64, th as f64 / h0 as f64);
        got.push((img, cam));
    }
    let mut images = Vec::with_capacity(indices.len());
    let mut cameras = Vec::with_capacity(indices.len());
    for (pos, &i) in indices.iter().enumerate() {
        let at = distinct.iter().position(|&v| v == i).unwrap_or(0);
        // Moved out at a view's last use, copied only for a view listed twice.
        let (img, cam) = if indices[pos + 1..].contains(&i) {
            got[at].clone()
        } else {
            (std::mem::take(&mut got[at].0), got[at].1.clone())
        };
        images.push(img);
        cameras.push(cam);
    }
    let content_size = pad.then_some((size.width as usize, size.height as usize));
    tracing::debug!(
        view = reference,
        loaded = fresh,
        resized = missing - fresh,
        cached = distinct.len() - missing,
        seconds = t_load.elapsed().as_secs_f64(),
        "problem"
    );
    let mask = match ref_view.load_mask()? {
        Some(m) => Some(
            crate::scene::mask::resize_mask(&m, th, tw)
                .map_err(|e| crate::limits::in_context(e, &format!("view {}", ref_view.name)))?,
        ),
        None => None,
    };
    Ok(DepthProblem { images, cameras, range, reference, view_indices: indices, content_size, mask })
}
