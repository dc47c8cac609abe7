//! The depth estimator: one reference view in, its refined depth and stage confidences out.
//!
//! [`Engine::estimate`] follows the spec: the problem's views, cameras and epipoles; the
//! features of every pair; then per stage the hypotheses of the cascade ([`cascade`]), the
//! warping of each source and its similarity entropy ([`warp`]), visibility, the weighted cost
//! volume through the 3D U-Net (`cost.rs`), depth and confidence (`depth.rs`); last the
//! refinement (`refine.rs`). The network's parts are computed by a [`Backend`]: the engine's own
//! kernels ([`crate::native`]) or ONNX Runtime ([`crate::onnx`]), chosen by
//! [`EngineOptions::backend`]; nothing here depends on which. On the device path
//! ([`EngineOptions::warp`], [`WarpPath::Graph`]) the backend runs the features and every stage as
//! graphs on its device ([`Backend::graph_cascade`]); the engine gives each stage its hypotheses
//! and homographies and does the refinement.

pub mod backend;
pub mod buffers;
pub mod cascade;
mod cost;
mod depth;
mod estimate;
pub mod image_cache;
mod memory;
pub(crate) mod options;
pub(crate) mod problem;
mod refine;
pub mod warp;

use std::time::Instant;

use nalgebra::Matrix4;
use ndarray::{s, Array2, Array3, ArrayView2, ArrayView3};

pub use backend::{Backend, CostLayout, PlanStage, Slab, StageFeatures, StagePlan, Work};
pub use estimate::{DepthEstimate, StageOutput, Timings};
pub use image_cache::ImageCache;
pub use memory::{check_memory, reserve};
pub use options::{
    BackendKind, EngineOptions, Resolution, Tuning, WarpPath, DEFAULT_FEATURE_PIXELS, LEAN_PIXELS,
};
pub use problem::DepthProblem;
pub use refine::REFINE_MARGIN;

use crate::engine::buffers::Pool;
use crate::engine::cascade::{stage_hypotheses, BaseRange};
use crate::engine::options::invalid;
use crate::engine::warp::{pair_entropy, CostSource, WarpMatrix};
use crate::error::{Error, Result};
use crate::geometry::camera::Camera;
use crate::geometry::epipole::{half_res_epipoles, EpipolePair};
use crate::io::models::ModelSet;
use crate::native::NativeBackend;
use crate::onnx::OnnxBackend;
use crate::scene::Scene;

/// Feature scale of each stage relative to the network input.
const STAGE_SCALES: [f64; 3] = [0.125, 0.25, 0.5];

/// CDS-MVSNet on one [`Backend`]. Cheap to share across threads; backend calls are serialised.
pub struct Engine {
    options: EngineOptions,
    tuning: Tuning,
    models: ModelSet,
    backend: Box<dyn Backend>,
    /// Buffers kept from one estimate to the next unless running lean (fresh buffers would be
    /// fresh pages, faulted in again for every view).
    scratch: Pool,
    /// The memory the process may use ([`crate::limits::memory_limit`], read when the engine
    /// opens); each problem is checked against it before its images are loaded.
    memory_limit: Option<crate::limits::MemoryLimit>,
}

impl Engine {
    /// Open the backend [`EngineOptions::backend`] names on `models`, with the default
    /// [`Tuning`].
    pub fn new(models: ModelSet, options: EngineOptions) -> Result<Self> {
        Self::with_tuning(models, options, Tuning::default())
    }

    /// [`Engine::new`] with explicit [`Tuning`] (benchmarks, experiments).
    pub fn with_tuning(models: ModelSet, options: EngineOptions, tuning: Tuning) -> Result<Self> {
        options.validate()?;
        let baked = models.manifest.temperature;
        if (baked - options.temperature).abs() > 1e-12 * baked.abs().max(1.0) {
            return Err(invalid(
                "temperature",
                options.temperature,
                format!(
                    "the graphs in {} were exported with temperature {baked}; re-export with \
                     `python -m cdsmvs.export --temperature {}` or drop the option",
                    models.dir.display(),
                    options.temperature
                ),
            ));
        }
        if options.may_run_lean() {
            crate::onnx::runtime::release_large_frees(1 << 20);
        }
        let backend = open_backend(&models, &options, &tuning)?;
        tracing::debug!(backend = %backend.kind(), "engine");
        let memory_limit = crate::limits::memory_limit();
        Ok(Self { options, tuning, models, backend, scratch: Pool::default(), memory_limit })
    }

    /// The tuning the engine was opened with.
    pub fn tuning(&self) -> &Tuning {
        &self.tuning
    }

    /// The backend in use ([`BackendKind::Auto`] resolved).
    pub fn backend(&self) -> BackendKind {
        self.backend.kind()
    }

    pub fn options(&self) -> &EngineOptions {
        &self.options
    }

    pub fn models(&self) -> &ModelSet {
        &self.models
    }

    /// Load and resize the reference view `reference` of `scene` and its best sources.
    pub fn problem(&self, scene: &Scene, reference: usize) -> Result<DepthProblem> {
        self.problem_cached(scene, reference, &mut ImageCache::new(0))
    }

    /// [`Engine::problem`] taking the views' resized images from `cache` when it holds them and
    /// keeping those it loads there (the views of neighbouring references overlap).
    ///
    /// First the options are checked against the memory limit for the scene's largest view
    /// ([`check_memory`]): sizes that cannot fit are an error here, before any
    /// buffer is allocated, for every caller (the command line, the Python module, embedders).
    pub fn problem_cached(
        &self,
        scene: &Scene,
        reference: usize,
        cache: &mut ImageCache,
    ) -> Result<DepthProblem> {
        self.check_memory(scene)?;
        problem::load_problem(&self.options, scene, reference, cache)
    }

    /// Checks that the largest depth map of `scene` fits in the memory limit the engine found (or
    /// was given with [`Engine::set_memory_limit`]); returns the estimate in bytes (0: no limit).
    pub fn check_memory(&self, scene: &Scene) -> Result<u64> {
        match self.memory_limit {
            Some(limit) => memory::check_memory(&self.options, scene, limit),
            None => Ok(0),
        }
    }

    /// Replaces the memory limit problems are checked against (`None`: no check).
    pub fn set_memory_limit(&mut self, limit: Option<crate::limits::MemoryLimit>) {
        self.memory_limit = limit;
    }

    /// Estimate the depth of `problem`'s reference view.
    pub fn estimate(&self, problem: &DepthProblem) -> Result<DepthEstimate> {
        let what = format!("the depth map of view {}", problem.reference);
        buffers::catch_alloc_failure(&what, || self.estimate_unguarded(problem))
    }

    /// [`Engine::estimate`], a refused buffer unwinding ([`buffers::AllocFailed`]).
    fn estimate_unguarded(&self, problem: &DepthProblem) -> Result<DepthEstimate> {
        let t_all = Instant::now();
        let mut timings = Timings::default();
        let (hh, ww) = check_problem(problem)?;
        let work = Work { pool: &self.scratch, lean: self.options.lean(hh * ww) };
        // What the buffers of this depth map will take beyond what the process holds: asked of the
        // system first, so that a failure is an error and not an abort (see memory::reserve).
        let need = memory::view_estimate(&self.options, ww as u64, hh as u64)
            .saturating_sub(crate::limits::BASE_MEMORY)
            .saturating_sub(self.scratch.held_bytes());
        memory::reserve(need, &format!("the depth map of view {} at {ww}x{hh}", problem.reference))?;

        let epipoles: Vec<EpipolePair> =
            problem.cameras[1..].iter().map(|src| half_res_epipoles(&problem.cameras[0], src)).collect();
        let stages = if self.backend.has_graph_cascade() {
            self.graph_stages(problem, &epipoles, &mut timings)?
        } else {
            self.host_stages(problem, &epipoles, work, &mut timings)?
        };

        let t = Instant::now();
        let range = problem.range;
        let dr = [range.min_f32(), range.max_f32(), range.hypothesis_interval()];
        let image = problem.images[0].view();
        let refined = refine::refine(
            self.backend.as_ref(),
            image,
            &stages[2].depth,
            dr,
            self.tuning.refine_pixels,
            work,
        )?;
        timings.refine += t.elapsed().as_secs_f64();

        let (mut depth, stages) = crop_to_content(problem, refined, stages)?;
        if let Some(mask) = &problem.mask {
            if mask.dim() != depth.dim() {
                return Err(Error::Shape(format!(
                    "the mask of view {} is {:?}, its depth map {:?}; give the problem a mask of the depth map's size",
                    problem.reference,
                    mask.dim(),
                    depth.dim()
                )));
            }
            depth.zip_mut_with(mask, |d, &masked| {
                if masked {
                    *d = 0.0;
                }
            });
        }
        timings.total = t_all.elapsed().as_secs_f64();
        tracing::debug!(
            view = problem.reference,
            features = timings.features,
            warp = timings.warp,
            visibility = timings.visibility,
            regularisation = timings.regularisation,
            refine = timings.refine,
            total = timings.total,
            "estimate timings"
        );
        Ok(DepthEstimate {
            depth,
            camera: problem.cameras[0].clone(),
            stages,
            range,
            reference: problem.reference,
            timings,
        })
    }

    /// The features, then every stage with the warping and cost volumes on the host.
    fn host_stages(
        &self,
        problem: &DepthProblem,
        epipoles: &[EpipolePair],
        work: Work<'_>,
        timings: &mut Timings,
    ) -> Result<Vec<StageOutput>> {
        let t = Instant::now();
        let features = self.backend.features(problem, epipoles, work)?;
        timings.features += t.elapsed().as_secs_f64();
        tracing::debug!(seconds = t.elapsed().as_secs_f64(), "features");
        let mut stages: Vec<StageOutput> = Vec::with_capacity(3);
        for (s, sf) in features.into_iter().enumerate() {
            let prev = stages.last().map(|st| st.depth.view());
            let out = self.stage(s, sf, problem, prev, work, timings)?;
            stages.push(out);
        }
        Ok(stages)
    }

    /// The device path: the backend runs the features and the stages as graphs; the engine
    /// gives each stage its hypotheses and homographies.
    fn graph_stages(
        &self,
        problem: &DepthProblem,
        epipoles: &[EpipolePair],
        timings: &mut Timings,
    ) -> Result<Vec<StageOutput>> {
        let mut plan = |s: usize, prev: Option<ArrayView2<'_, f32>>, size: (usize, usize)| {
            let hypotheses = self.hypotheses(&problem.range, s, prev, image_size(problem), size)?;
            Ok(StagePlan { hypotheses, warps: warp_matrices(problem, s)? })
        };
        self.backend.graph_cascade(problem, epipoles, &mut plan, timings)
    }

    /// One stage of the cascade: hypotheses, warping and entropy, visibility, the weighted cost
    /// volume through the 3D U-Net, depth and confidence.
    fn stage(
        &self,
        s: usize,
        mut sf: StageFeatures,
        problem: &DepthProblem,
        prev: Option<ArrayView2<'_, f32>>,
        work: Work<'_>,
        timings: &mut Timings,
    ) -> Result<StageOutput> {
        let t = Instant::now();
        let (hs, ws) = sf.size;
        let hw = hs * ws;
        let npairs = sf.srcs.len();
        let c = sf.srcs.first().map_or(0, |p| p.dim().0);
        let d = self.options.ndepths[s];
        let hyp = self.hypotheses(&problem.range, s, prev, image_size(problem), (hs, ws))?;
        let mats = warp_matrices(problem, s)?;
        let mut entropy = vec![0f32; npairs * hw];
        for (i, e) in entropy.chunks_mut(hw).enumerate() {
            pair_entropy(&sf.srcs[i], &sf.refs[i], &mats[i], hyp.view(), e)?;
        }
        timings.warp += t.elapsed().as_secs_f64();

        let t = Instant::now();
        let vis = self.backend.visibility(s, &entropy, &sf.curvature, npairs, (hs, ws), work)?;
        drop(entropy);
        timings.visibility += t.elapsed().as_secs_f64();

        let t = Instant::now();
        cost::weight_references(&mut sf.refs, &vis, c, ws, hw);
        let sources: Vec<CostSource<'_>> =
            (0..npairs).map(|i| CostSource { src: &sf.srcs[i], m: mats[i], weights: &sf.refs[i] }).collect();
        let (skip, t_conv0) = cost::conv0_over_slabs(
            self.backend.as_ref(),
            s,
            &sources,
            hyp.view(),
            c,
            self.tuning.cost_slab_bytes,
            work,
        )?;
        drop(sources);
        recycle_features(sf, work);
        timings.warp += t.elapsed().as_secs_f64() - t_conv0;
        timings.regularisation += t_conv0;

        let t = Instant::now();
        let chunk = (self.tuning.cost_slab_bytes / ((hs + 2) * (ws + 2) * 32)).saturating_sub(2).max(1);
        let logits = self.backend.logits(s, &skip, (d, hs, ws), chunk, work)?;
        work.pool.put(skip);
        let hyp_std = hyp.as_standard_layout();
        let (depth, confidence) =
            depth::depth_and_confidence(&logits, hyp_std.as_slice().unwrap_or(&[]), d, hs, ws)?;
        timings.regularisation += t.elapsed().as_secs_f64();
        tracing::debug!(stage = s + 1, conv0 = t_conv0, rest = t.elapsed().as_secs_f64(), "regularisation");
        Ok(StageOutput { depth, confidence })
    }

    /// Stage `s`'s hypotheses `[D, hs, ws]` for an image of `image` (height, width), checked
    /// against the stage's feature size `(hs, ws)`.
    fn hypotheses(
        &self,
        range: &BaseRange,
        s: usize,
        prev: Option<ArrayView2<'_, f32>>,
        (hh, ww): (usize, usize),
        (hs, ws): (usize, usize),
    ) -> Result<Array3<f32>> {
        let d = self.options.ndepths[s];
        let hyp = stage_hypotheses(range, s + 1, prev, d, self.options.ratios[s], hh, ww)?;
        if hyp.dim() != (d, hs, ws) {
            return Err(Error::Model(format!(
                "stage {} features are {hs}x{ws} but the hypotheses are {:?}; the backend does not fit the engine",
                s + 1,
                hyp.dim()
            )));
        }
        Ok(hyp)
    }
}

/// The backend an engine with `options` runs ([`BackendKind::Native`] or [`BackendKind::Onnx`]):
/// `auto` is native where the device is the CPU, the stages are not graphs, and the CPU has
/// AVX-512 or AVX2+FMA. The depth store records it (its results differ from the other's).
pub fn resolved_backend(options: &EngineOptions) -> BackendKind {
    match options.backend {
        // The device path runs the exported graphs.
        BackendKind::Auto if options.graph_warp() || !options.device.is_cpu() => BackendKind::Onnx,
        BackendKind::Auto if NativeBackend::available() => BackendKind::Native,
        BackendKind::Auto => BackendKind::Onnx,
        other => other,
    }
}

/// The ONNX Runtime build this process loaded (`commit 6af1a93`, with the release branch where
/// the build names one, from the library's build information), or `None` before one is loaded: the store
/// records it for ONNX runs, whose numbers another build may change.
pub fn onnxruntime_build() -> Option<String> {
    crate::onnx::runtime::loaded_library()?;
    let info = ort::info();
    let field = |key: &str| info.split(',').find_map(|p| p.trim().split_once(key).map(|(_, v)| v.trim()));
    Some(match (field("git-branch="), field("git-commit-id=")) {
        // pip's builds name no branch (`HEAD`): the commit alone identifies the build.
        (Some("HEAD"), Some(commit)) => format!("commit {commit}"),
        (Some(branch), Some(commit)) => format!("{branch} commit {commit}"),
        _ => info.chars().take(200).collect(),
    })
}

/// The backend `options` asks for (see [`resolved_backend`]).
fn open_backend(models: &ModelSet, options: &EngineOptions, tuning: &Tuning) -> Result<Box<dyn Backend>> {
    Ok(match resolved_backend(options) {
        BackendKind::Native => Box::new(NativeBackend::open(models, options, tuning)?),
        _ => {
            if options.backend == BackendKind::Auto && options.device.is_cpu() && !options.graph_warp() {
                tracing::info!("this CPU lacks AVX-512 and AVX2+FMA: the network runs through ONNX Runtime");
            }
            Box::new(OnnxBackend::open(models, options, tuning)?)
        }
    })
}

/// The network input's `(height, width)` after checking the problem's shapes.
fn check_problem(problem: &DepthProblem) -> Result<(usize, usize)> {
    let v = problem.images.len();
    if v < 2 || problem.cameras.len() != v {
        return Err(Error::Scene("a depth problem needs a reference and at least one source".into()));
    }
    let (_, hh, ww) = problem.images[0].dim();
    if hh % 64 != 0 || ww % 64 != 0 {
        return Err(invalid(
            "image size",
            format!("{ww}x{hh}"),
            "network input sides must be multiples of 64",
        ));
    }
    for (i, img) in problem.images.iter().enumerate() {
        if img.dim() != (3, hh, ww) {
            return Err(Error::Scene(format!(
                "view {i} of the problem is {:?}, the reference is [3, {hh}, {ww}]; resize all views alike",
                img.dim()
            )));
        }
    }
    Ok((hh, ww))
}

fn image_size(problem: &DepthProblem) -> (usize, usize) {
    let (_, hh, ww) = problem.images[0].dim();
    (hh, ww)
}

/// Per source, the homography of stage `s` from the reference's pixels to the source's.
fn warp_matrices(problem: &DepthProblem, s: usize) -> Result<Vec<WarpMatrix>> {
    let f = STAGE_SCALES[s];
    let inv_ref = stage_projection(&problem.cameras[0], f)
        .try_inverse()
        .ok_or_else(|| Error::Scene(format!("reference camera of view {} is singular", problem.reference)))?;
    Ok(problem.cameras[1..]
        .iter()
        .map(|cam| WarpMatrix::from_matrix(&(stage_projection(cam, f) * inv_ref)))
        .collect())
}

fn stage_projection(cam: &Camera, f: f64) -> Matrix4<f64> {
    cam.scaled(f, f).projection()
}

/// Gives a stage's feature buffers back to the pool, or frees them when running lean (fresh
/// feature buffers each view were a third of the page faults at 640x512; lean runs free them
/// before the rest of the U-Net instead).
fn recycle_features(sf: StageFeatures, work: Work<'_>) {
    if work.lean {
        drop(sf);
    } else {
        sf.refs.into_iter().for_each(|r| r.recycle(work.pool));
        sf.srcs.into_iter().for_each(|p| p.recycle(work.pool));
    }
}

/// Crops the refined depth and the stages to the image content of a padded problem.
fn crop_to_content(
    problem: &DepthProblem,
    refined: Array2<f32>,
    stages: Vec<StageOutput>,
) -> Result<(Array2<f32>, Vec<StageOutput>)> {
    let Some((cw, ch)) = problem.content_size else { return Ok((refined, stages)) };
    let crop = |a: &Array2<f32>, f: usize| {
        let part = a.slice(s![..ch.div_ceil(f).min(a.nrows()), ..cw.div_ceil(f).min(a.ncols())]);
        crate::limits::try_copy(part, || {
            format!("the output of view {} cropped to {}x{}", problem.reference, part.ncols(), part.nrows())
        })
    };
    let st = stages
        .iter()
        .zip([8usize, 4, 2])
        .map(|(o, f)| Ok(StageOutput { depth: crop(&o.depth, f)?, confidence: crop(&o.confidence, f)? }))
        .collect::<Result<_>>()?;
    Ok((crop(&refined, 1)?, st))
}

/// Shape of a view (for tests and callers that build problems by hand).
pub fn image_dims(img: ArrayView3<f32>) -> (usize, usize) {
    let (_, h, w) = img.dim();
    (h, w)
}
