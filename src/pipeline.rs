//! Scene in, depth maps and a fused cloud out: the glue the binary and embedding programs use.

use std::path::{Path, PathBuf};

use ndarray::{Array2, Array3};

use crate::engine::cascade::BaseRange;
use crate::engine::{DepthEstimate, DepthProblem, Engine, ImageCache};
use crate::error::{Error, Result};
use crate::fusion::geometry::ViewGeometry;
use crate::fusion::FusionView;
use crate::geometry::camera::Camera;
use crate::io::depth_maps::{write_confidence_png, write_depth_colour_png, write_exr, write_pfm, ExrChannel};
use crate::scene::{BoundingBox, Scene};

/// Refuses a fusion that kept no point, saying why: a cloud without points is never a result.
/// `summary` is the fusion's ([`crate::fusion::FusedCloud::summary`]).
pub fn check_cloud_not_empty(summary: &crate::fusion::FusionSummary) -> Result<()> {
    if summary.num_points > 0 {
        return Ok(());
    }
    let views = summary.views.len();
    let valid: usize = summary.views.iter().map(|v| v.valid_pixels).sum();
    let why = if views == 0 {
        "no view was fused".to_string()
    } else if views == 1 {
        "only one depth map was fused, and a point needs other views to confirm it; estimate more views \
         (--refs), or take the depth map itself (--depth-dir)"
            .to_string()
    } else if valid == 0 {
        format!(
            "none of the {views} depth maps has a depth left to fuse: every pixel is masked (the masks' 0 pixels), \
             within --range-end-mask of its depth range's ends, outside the scene's volume (--no-volume-crop keeps \
             those) or below --prob-thresholds; check the masks and the cameras' depth ranges"
        )
    } else {
        format!(
            "{valid} depths of {views} depth maps were fused, but none was confirmed by enough other views: the \
             views may see nothing in common (cameras that look away from the scene, wrong poses or depth ranges), \
             or the fusion thresholds are too strict (gipuma: --num-consistent, --disp-thresh; consistency: \
             --min-views, --reproj-px, --rel-depth)"
        )
    };
    Err(Error::Fusion(format!("the fused cloud has no point: {why}")))
}

/// Colours of the problem's reference image (`[3, H, W]` in `[0, 1]`) as `[H, W, 3]` bytes,
/// cropped to `(h, w)`.
/// [`Error::OutOfMemory`] when the system refuses the bytes.
pub fn reference_colors(problem: &DepthProblem, h: usize, w: usize) -> Result<Array3<u8>> {
    let img = &problem.images[0];
    let mut out = crate::limits::try_array(ndarray::Ix3(h, w, 3), 0u8, || {
        format!("the colours of view {} at {w}x{h}", problem.reference)
    })?;
    out.indexed_iter_mut()
        .for_each(|((y, x, c), o)| *o = (img[[c, y, x]] * 255.0).round().clamp(0.0, 255.0) as u8);
    Ok(out)
}

/// Which estimated depths are dropped (set to 0) before fusion, whatever the fusion settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthMask {
    /// Depths within this many base intervals of either end of the view's searched range (0: off).
    /// The cascade clamps its hypotheses to the range, so a surface beyond it (a floor running
    /// towards the camera, a backdrop) is estimated at the end: the clamp, not a measurement.
    pub range_end_intervals: f64,
    /// Drop depths whose point lies outside the scene's [`Scene::volume`], when it has one.
    pub crop_to_volume: bool,
}

impl Default for DepthMask {
    /// One base interval at each end, cropped to the scene's volume.
    fn default() -> Self {
        Self { range_end_intervals: 1.0, crop_to_volume: true }
    }
}

impl DepthMask {
    /// No masking at all: the estimates go to fusion as the network gave them.
    pub fn off() -> Self {
        Self { range_end_intervals: 0.0, crop_to_volume: false }
    }

    pub fn validate(&self) -> Result<()> {
        if !(self.range_end_intervals.is_finite() && self.range_end_intervals >= 0.0) {
            return Err(Error::InvalidOption {
                name: "--range-end-mask",
                value: self.range_end_intervals.to_string(),
                msg: "must be a number of base depth intervals >= 0 (0 switches the mask off, default 1)"
                    .into(),
            });
        }
        Ok(())
    }
}

/// Pixels of one depth map that [`mask_depth`] dropped, by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MaskCounts {
    /// Within `range_end_intervals` of either end of the range (or beyond it).
    pub range_end: usize,
    /// Inside the range but outside the scene's volume.
    pub outside_volume: usize,
}

/// Sets to 0 the depths of `depth` (seen by `camera`, searched over `range`) that `mask` drops:
/// those within `mask.range_end_intervals` base intervals of `range`'s first or last hypothesis, and,
/// with `mask.crop_to_volume`, those whose point lies outside `volume`. An end band that would leave
/// nothing of the range (too few hypotheses) is not applied.
pub fn mask_depth(
    depth: &mut Array2<f32>,
    camera: &Camera,
    range: &BaseRange,
    volume: Option<&BoundingBox>,
    mask: &DepthMask,
) -> MaskCounts {
    let mut counts = MaskCounts::default();
    let band = mask.range_end_intervals * range.interval;
    let (lo, hi) = (range.depth_min + band, range.depth_max - band);
    let ends = (band > 0.0 && lo < hi).then_some((lo, hi));
    if band > 0.0 && ends.is_none() {
        tracing::warn!(
            intervals = mask.range_end_intervals,
            hypotheses = range.num,
            "the range-end mask would cover the whole depth range; not applied"
        );
    }
    let volume = volume.filter(|_| mask.crop_to_volume);
    // A camera that cannot back-project leaves the crop to fusion, which rejects such views.
    let geom = volume.and_then(|_| ViewGeometry::new(camera));
    for ((y, x), d) in depth.indexed_iter_mut() {
        if !(*d > 0.0 && d.is_finite()) {
            continue;
        }
        let z = f64::from(*d);
        if ends.is_some_and(|(lo, hi)| z < lo || z > hi) {
            *d = 0.0;
            counts.range_end += 1;
        } else if let (Some(b), Some(g)) = (volume, &geom) {
            let p = g.back_project(x as f64, y as f64, z);
            if !b.contains(&nalgebra::Vector3::from(p)) {
                *d = 0.0;
                counts.outside_volume += 1;
            }
        }
    }
    counts
}

/// The fusion input of one estimate: refined depth, its camera, the stage confidences at the
/// depth's resolution and the reference colours, with the default [`DepthMask`] applied;
/// [`Error::OutOfMemory`] when the system refuses their copies.
pub fn fusion_view(scene: &Scene, problem: &DepthProblem, est: &DepthEstimate) -> Result<FusionView> {
    fusion_view_masked(scene, problem, est, &DepthMask::default())
}

/// [`fusion_view`] with the given mask ([`DepthMask::off`]: the depth as estimated).
pub fn fusion_view_masked(
    scene: &Scene,
    problem: &DepthProblem,
    est: &DepthEstimate,
    mask: &DepthMask,
) -> Result<FusionView> {
    let (h, w) = est.depth.dim();
    let name = scene.views[est.reference].name.clone();
    let mut depth =
        crate::limits::try_copy(est.depth.view(), || format!("the depth map of view {name} at {w}x{h}"))?;
    let counts = mask_depth(&mut depth, &est.camera, &est.range, scene.volume.as_ref(), mask);
    tracing::debug!(
        view = %name,
        range_end = counts.range_end,
        outside_volume = counts.outside_volume,
        "depths dropped before fusion"
    );
    Ok(FusionView {
        camera: est.camera.clone(),
        depth,
        confidence: (0..est.stages.len()).map(|s| est.confidence_full(s)).collect::<Result<_>>()?,
        colors: reference_colors(problem, h, w)?,
        normals: None,
        name,
    })
}

/// Files written for one view by [`write_depth_outputs`].
#[derive(Debug, Clone)]
pub struct DepthFiles {
    pub pfm: PathBuf,
    pub exr: PathBuf,
    pub png: PathBuf,
    pub confidence: Vec<PathBuf>,
}

/// The files [`write_depth_outputs`] writes for view `name` into `dir` (three confidence stages),
/// for checking them against the inputs before any work
/// ([`crate::io::outputs::check_files_not_input`]).
pub fn depth_output_paths(dir: &Path, name: &str) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> =
        ["pfm", "exr", "png"].iter().map(|ext| dir.join(format!("{name}.{ext}"))).collect();
    v.extend((1..=3).map(|s| dir.join(format!("{name}_conf{s}.pfm"))));
    v.push(dir.join(format!("{name}_conf.png")));
    v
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
    /// one (one view ahead at most, so one more problem is in memory: ~70 MB at 1536x1152).
    /// On by default: at 1536x1152 loading takes ~0.3 s a view, which the estimate's less
    /// parallel stretches absorb.
    pub prefetch: bool,
    /// Byte budget of the [`ImageCache`] shared by the views (0: none). The default, 32 MiB,
    /// holds 8 resized images at 640x512 or 5 decoded DTU images (1600x1200) at 1536x1152.
    pub cache_bytes: usize,
}

impl Default for LoadOptions {
    /// Prefetch on, a 32 MiB cache.
    fn default() -> Self {
        Self { prefetch: true, cache_bytes: 32 << 20 }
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
        std::thread::Builder::new()
            .name("cdsmvs-prefetch".into())
            .spawn_scoped(sc, move || {
                let mut cache = ImageCache::new(opts.cache_bytes);
                for &r in refs {
                    if tx.send((r, engine.problem_cached(scene, r, &mut cache))).is_err() {
                        break; // the caller stopped
                    }
                }
            })
            .map_err(|e| Error::Scene(format!("could not start the image prefetch thread: {e}")))?;
        for (r, problem) in rx {
            each(r, problem)?;
        }
        Ok(())
    })
}

/// The reference views `--refs` names: `None` is every view of a scene of `views` views; otherwise
/// comma-separated view indices, each below `views`. A view named twice is estimated once (in the
/// order first named), with a warning: estimating it twice would fuse it with itself.
pub fn parse_refs(text: Option<&str>, views: usize) -> Result<Vec<usize>> {
    let Some(text) = text else { return Ok((0..views).collect()) };
    let bad = |msg: String| Error::InvalidOption { name: "--refs", value: text.to_string(), msg };
    let mut out: Vec<usize> = Vec::new();
    for t in text.split(',') {
        let i: usize = t.trim().parse().map_err(|_| bad(format!("`{}` is not a view index", t.trim())))?;
        if i >= views {
            return Err(bad(format!("view index {i} is out of range (the scene has {views} views)")));
        }
        if out.contains(&i) {
            tracing::warn!("--refs names view {i} more than once; it is estimated once");
        } else {
            out.push(i);
        }
    }
    Ok(out)
}

/// Hand each reference view in `refs` to `each` with its problem and estimate, in order. With one
/// engine this is [`for_each_problem`] followed by [`Engine::estimate`]; with several (one per
/// device) the views are dealt to the engines as they become free, each engine on its own thread
/// loading its next view itself, and the results are handed on in the order of `refs`. A load
/// error is handed to `each` as the problem's error (the estimate is then `None`); an estimate
/// error stops the run.
pub fn for_each_estimate<F>(
    engines: &[Engine],
    scene: &Scene,
    refs: &[usize],
    opts: LoadOptions,
    mut each: F,
) -> Result<()>
where
    F: FnMut(usize, Result<(DepthProblem, DepthEstimate)>) -> Result<()>,
{
    match engines {
        [] => Err(Error::Scene("no engine to estimate with".into())),
        [engine] => for_each_problem(engine, scene, refs, opts, |r, problem| {
            let loaded = match problem {
                Ok(p) => p,
                Err(e) => return each(r, Err(e)),
            };
            let est = engine.estimate(&loaded)?;
            each(r, Ok((loaded, est)))
        }),
        _ => deal(engines, scene, refs, opts, each),
    }
}

type Dealt = (usize, Result<(DepthProblem, DepthEstimate)>, bool);

/// [`for_each_estimate`] over several engines: a shared counter deals the views, a channel brings
/// the results back, and a reorder buffer restores the order of `refs`.
fn deal<F>(engines: &[Engine], scene: &Scene, refs: &[usize], opts: LoadOptions, mut each: F) -> Result<()>
where
    F: FnMut(usize, Result<(DepthProblem, DepthEstimate)>) -> Result<()>,
{
    use std::collections::BTreeMap;
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

    let next = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    std::thread::scope(|sc| {
        let (tx, rx) = std::sync::mpsc::channel::<Dealt>();
        for engine in engines {
            let (tx, next, stop) = (tx.clone(), &next, &stop);
            sc.spawn(move || {
                let mut cache = ImageCache::new(opts.cache_bytes / engines.len());
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= refs.len() || stop.load(Ordering::Relaxed) {
                        break;
                    }
                    let r = refs[i];
                    // `true`: the error is the estimate's, which stops the run.
                    let item = match engine.problem_cached(scene, r, &mut cache) {
                        Err(e) => (i, Err(e), false),
                        Ok(p) => match engine.estimate(&p) {
                            Ok(est) => (i, Ok((p, est)), false),
                            Err(e) => (i, Err(e), true),
                        },
                    };
                    if tx.send(item).is_err() {
                        break;
                    }
                }
            });
        }
        drop(tx);
        let mut pending: BTreeMap<usize, (Result<(DepthProblem, DepthEstimate)>, bool)> = BTreeMap::new();
        let mut want = 0;
        let mut result = Ok(());
        for (i, item, fatal) in rx {
            pending.insert(i, (item, fatal));
            while let Some((item, fatal)) = pending.remove(&want) {
                let r = refs[want];
                want += 1;
                let res = match item {
                    Err(e) if fatal => Err(e),
                    other => each(r, other),
                };
                if let Err(e) = res {
                    stop.store(true, Ordering::Relaxed);
                    result = Err(e);
                    break;
                }
            }
            if result.is_err() {
                break;
            }
        }
        result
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

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Matrix4, Vector3};

    #[test]
    fn refs_are_checked_and_deduplicated() {
        assert_eq!(parse_refs(None, 3).unwrap(), vec![0, 1, 2]);
        assert_eq!(parse_refs(Some("2, 0,2,0"), 3).unwrap(), vec![2, 0]);
        let e = parse_refs(Some("0,3"), 3).unwrap_err().to_string();
        assert!(e.contains("--refs") && e.contains("view index 3 is out of range"), "{e}");
        let e = parse_refs(Some("0,x"), 3).unwrap_err().to_string();
        assert!(e.contains("`x` is not a view index"), "{e}");
    }

    #[test]
    fn mask_drops_range_ends_and_points_outside_the_volume() {
        let k = Matrix3::new(100.0, 0.0, 32.0, 0.0, 100.0, 24.0, 0.0, 0.0, 1.0);
        let camera = Camera::new(k, Matrix4::identity());
        // Hypotheses 1.00, 1.01, .., 2.91.
        let range = BaseRange { depth_min: 1.0, interval: 0.01, depth_max: 2.91, num: 192 };
        let volume = BoundingBox { min: Vector3::new(-0.1, -0.1, 1.2), max: Vector3::new(0.1, 0.1, 2.95) };
        let mut depth = Array2::<f32>::from_elem((48, 64), 1.5);
        // (depth, after masking) on the row of the principal point, next to the optical axis.
        let cases = [(1.005, 0.0), (2.905, 0.0), (0.5, 0.0), (1.5, 1.5), (1.3, 1.3), (0.0, 0.0)];
        for (i, &(d, _)) in cases.iter().enumerate() {
            depth[[24, 30 + i]] = d;
        }
        depth[[24, 36]] = f32::NAN;
        let all = 48 * 64;

        let mut d = depth.clone();
        let c = mask_depth(&mut d, &camera, &range, Some(&volume), &DepthMask::default());
        for (i, &(_, want)) in cases.iter().enumerate() {
            assert_eq!(d[[24, 30 + i]], want, "case {i}");
        }
        assert!(d[[24, 36]].is_nan(), "no depth stays as it was");
        // Far from the axis the 1.5 m points leave the 0.2 m wide volume.
        assert_eq!(d[[0, 0]], 0.0);
        assert_eq!(c.range_end, 3);
        // At 1.5 m the volume spans pixels 26..=38 x 18..=30; the cases all lie in that window.
        let inside = d.iter().filter(|v| **v > 0.0).count();
        assert_eq!(inside, 13 * 13 - cases.len() - 1 + 2, "kept {inside}");
        assert_eq!(c.outside_volume, all - 13 * 13);

        // Without a volume (or with the crop off) only the ends go.
        for (vol, mask) in [
            (None, DepthMask::default()),
            (Some(&volume), DepthMask { crop_to_volume: false, ..Default::default() }),
        ] {
            let mut d = depth.clone();
            let c = mask_depth(&mut d, &camera, &range, vol, &mask);
            assert_eq!(c, MaskCounts { range_end: 3, outside_volume: 0 });
            assert_eq!(d[[0, 0]], 1.5);
        }
        // Two intervals also drop 1.015.
        let mut d = depth.clone();
        d[[0, 1]] = 1.015;
        let mask = DepthMask { range_end_intervals: 2.0, crop_to_volume: false };
        assert_eq!(mask_depth(&mut d, &camera, &range, None, &mask).range_end, 4);
        // Off: nothing changes.
        let mut d = depth.clone();
        assert_eq!(
            mask_depth(&mut d, &camera, &range, Some(&volume), &DepthMask::off()),
            MaskCounts::default()
        );
        assert_eq!(d.iter().filter(|v| **v > 0.0).count(), all - 2);
        // A band wider than the range is not applied.
        let mut d = depth.clone();
        let wide = DepthMask { range_end_intervals: 100.0, crop_to_volume: false };
        assert_eq!(mask_depth(&mut d, &camera, &range, None, &wide).range_end, 0);

        assert!(DepthMask { range_end_intervals: -1.0, ..Default::default() }.validate().is_err());
        let msg = DepthMask { range_end_intervals: f64::NAN, ..Default::default() }.validate().unwrap_err();
        assert!(msg.to_string().contains("--range-end-mask"), "{msg}");
        DepthMask::default().validate().unwrap();
    }
}
