//! Scene in, depth maps and a fused cloud out: the glue the binary and embedding programs use.

use std::path::{Path, PathBuf};

use ndarray::{Array2, Array3};

use crate::depth_io::{write_confidence_png, write_depth_colour_png, write_exr, write_pfm, ExrChannel};
use crate::engine::{DepthEstimate, DepthProblem, Engine, ImageCache};
use crate::error::{Error, Result};
use crate::fusion::FusionView;
use crate::scene::Scene;

/// Colours of the problem's reference image (`[3, H, W]` in `[0, 1]`) as `[H, W, 3]` bytes,
/// cropped to `(h, w)`.
pub fn reference_colors(problem: &DepthProblem, h: usize, w: usize) -> Array3<u8> {
    let img = &problem.images[0];
    Array3::from_shape_fn((h, w, 3), |(y, x, c)| (img[[c, y, x]] * 255.0).round().clamp(0.0, 255.0) as u8)
}

/// The fusion input of one estimate: refined depth, its camera, the stage confidences at the
/// depth's resolution and the reference colours.
pub fn fusion_view(scene: &Scene, problem: &DepthProblem, est: &DepthEstimate) -> FusionView {
    let (h, w) = est.depth.dim();
    FusionView {
        camera: est.camera.clone(),
        depth: est.depth.clone(),
        confidence: (0..est.stages.len()).map(|s| est.confidence_full(s)).collect(),
        colors: reference_colors(problem, h, w),
        normals: None,
        name: scene.views[est.reference].name.clone(),
    }
}

/// Files written for one view by [`write_depth_outputs`].
#[derive(Debug, Clone)]
pub struct DepthFiles {
    pub pfm: PathBuf,
    pub exr: PathBuf,
    pub png: PathBuf,
    pub confidence: Vec<PathBuf>,
}

/// Write `NAME.pfm` and `NAME.exr` (refined depth), `NAME.png` (colourised depth),
/// `NAME_conf{1,2,3}.pfm` and `NAME_conf.png` (finest stage confidence) into `dir`, atomically.
pub fn write_depth_outputs(dir: &Path, name: &str, est: &DepthEstimate) -> Result<DepthFiles> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let pfm = dir.join(format!("{name}.pfm"));
    let exr = dir.join(format!("{name}.exr"));
    let png = dir.join(format!("{name}.png"));
    write_pfm(&pfm, est.depth.view())?;
    write_exr(&exr, est.depth.view(), ExrChannel::Z)?;
    let range = (est.range.min_f32(), est.range.max_f32());
    write_depth_colour_png(&png, est.depth.view(), Some(range))?;
    let mut confidence = Vec::new();
    for (s, st) in est.stages.iter().enumerate() {
        let p = dir.join(format!("{name}_conf{}.pfm", s + 1));
        write_pfm(&p, st.confidence.view())?;
        confidence.push(p);
    }
    if let Some(last) = est.stages.last() {
        write_confidence_png(&dir.join(format!("{name}_conf.png")), last.confidence.view())?;
    }
    Ok(DepthFiles { pfm, exr, png, confidence })
}

/// Estimate one reference view of a scene (load, resize, run the network).
pub fn estimate_view(
    engine: &Engine,
    scene: &Scene,
    reference: usize,
) -> Result<(DepthProblem, DepthEstimate)> {
    let problem = engine.problem(scene, reference)?;
    let est = engine.estimate(&problem)?;
    Ok((problem, est))
}

/// How [`for_each_problem`] loads views.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoadOptions {
    /// Load the next view's images on a second thread while the caller works on the current
    /// one (one view ahead at most, so one more problem is in memory). Off by default: on two
    /// busy cores the loader competes with the estimate, and no gain was measurable at 640x512
    /// once the cache had cut loading to ~35 ms per view.
    pub prefetch: bool,
    /// Byte budget of the [`ImageCache`] of resized images shared by the views (0: none). The
    /// default, 24 MiB, holds 6 images at 640x512 (DTU, 5 views: loading fell from ~78 to
    /// ~35 ms per view) and one at 1536x1152.
    pub cache_bytes: usize,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self { prefetch: false, cache_bytes: 24 << 20 }
    }
}

/// Hand the problem of each reference view in `refs` to `each`, in order. With
/// [`LoadOptions::prefetch`] the next view loads while `each` runs (typically the estimate), so
/// decoding overlaps the network's less parallel parts. The first error `each` returns stops
/// the run and is returned; a load error is handed to `each` to decide.
pub fn for_each_problem<F>(
    engine: &Engine,
    scene: &Scene,
    refs: &[usize],
    opts: LoadOptions,
    mut each: F,
) -> Result<()>
where
    F: FnMut(usize, Result<DepthProblem>) -> Result<()>,
{
    if !opts.prefetch {
        let mut cache = ImageCache::new(opts.cache_bytes);
        for &r in refs {
            each(r, engine.problem_cached(scene, r, &mut cache))?;
        }
        return Ok(());
    }
    std::thread::scope(|sc| {
        // A rendezvous channel: the loader blocks with one finished problem until it is taken.
        let (tx, rx) = std::sync::mpsc::sync_channel(0);
        sc.spawn(move || {
            let mut cache = ImageCache::new(opts.cache_bytes);
            for &r in refs {
                if tx.send((r, engine.problem_cached(scene, r, &mut cache))).is_err() {
                    break; // the caller stopped
                }
            }
        });
        for (r, problem) in rx {
            each(r, problem)?;
        }
        Ok(())
    })
}

/// Median of the valid (positive, finite) values of a depth map, for summaries.
pub fn median_depth(depth: &Array2<f32>) -> Option<f32> {
    let mut v: Vec<f32> = depth.iter().copied().filter(|d| d.is_finite() && *d > 0.0).collect();
    if v.is_empty() {
        return None;
    }
    let mid = v.len() / 2;
    v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    Some(v[mid])
}
