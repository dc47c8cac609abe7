//! The depth estimator: one reference view in, its refined depth and stage confidences out.
//!
//! The network runs as exported ONNX graphs; everything between the calls (epipoles, per-level
//! cameras, the hypothesis schedule, homography warping and the accumulation over source views)
//! is done here.

pub mod cascade;
pub mod image_cache;
pub mod warp;

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use nalgebra::Matrix4;
use ndarray::{s, Array2, Array3, Array4, ArrayView3, ArrayViewD, Axis};
use ort::session::{RunOptions, Session};
use ort::value::{DynValue, TensorRef};
use rayon::prelude::*;

use crate::engine::cascade::{stage_hypotheses, BaseRange};
use crate::engine::warp::{
    accumulate_cost_padded, accumulate_cost_slices, pair_entropy, pixel_major, pixel_major_rows,
    pixel_major_rows_in, warp_source, AlignedVec, CostSource, PaddedPixels, WarpMatrix,
};
use crate::error::{Error, Result};
use crate::geometry::camera::Camera;
use crate::geometry::epipole::half_res_epipoles;
use crate::io::images::{
    downsample_nearest2, load_rgb8, nearest_half, network_size, pad_to_multiple, resize_rgb8,
};
use crate::io::models::ModelSet;
use crate::onnx::runtime::{environment, graph_constants, open_session, SessionOptions};
use crate::scene::Scene;

use crate::native::cost_body;
use crate::native::head;

use crate::native::conv::{ConvWeights, Pool, SlabLayout};
use crate::native::feature_net::{conv0_slab, conv0_weights, FeatureNet, Features};
use crate::native::refine::RefineNet;
use crate::native::visibility::VisNet;

pub use crate::engine::image_cache::ImageCache;
use crate::engine::image_cache::ImageKey;

/// How images are brought to the network's size (both sides multiples of 64).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Resolution {
    /// Scale so the long side is at most this many pixels, then round each side down to a
    /// multiple of 64 (intrinsics scaled to match).
    MaxSize(u32),
    /// Resize to exactly `width x height` (multiples of 64).
    Exact(u32, u32),
    /// Keep the pixels (scaled down only past `max_size`) and pad bottom/right with zeros to a
    /// multiple of 64; outputs are cropped back.
    Pad { max_size: Option<u32> },
}

/// Options of the depth estimator. [`EngineOptions::validate`] checks them.
#[derive(Debug, Clone)]
pub struct EngineOptions {
    /// Views per depth map, the reference included.
    pub views: usize,
    /// Base hypotheses spanning the depth range.
    pub numdepth: u32,
    /// Hypotheses per cascade stage.
    pub ndepths: [usize; 3],
    /// Interval ratios per stage (stage 1's is unused: it spans the whole range).
    pub ratios: [f32; 3],
    /// Factor on the cam files' depth interval (DTU evaluation 1.06).
    pub interval_scale: f64,
    pub resolution: Resolution,
    /// Threads for ONNX Runtime and the Rust side (0: one per core).
    pub threads: usize,
    /// Softmax temperature of the dynamic convolutions; must equal the graphs' (baked in at export).
    pub temperature: f64,
    /// An explicit ONNX Runtime library; otherwise it is searched for.
    pub ort_library: Option<PathBuf>,
}

impl Default for EngineOptions {
    fn default() -> Self {
        Self {
            views: 5,
            numdepth: 192,
            ndepths: [48, 32, 8],
            ratios: [4.0, 1.5, 0.75],
            interval_scale: 1.0,
            resolution: Resolution::MaxSize(1600),
            threads: 0,
            temperature: 0.01,
            ort_library: None,
        }
    }
}

fn invalid(name: &'static str, value: impl ToString, msg: impl Into<String>) -> Error {
    Error::InvalidOption { name, value: value.to_string(), msg: msg.into() }
}

impl EngineOptions {
    /// Check every option; the error names the option, its value and what is accepted.
    pub fn validate(&self) -> Result<()> {
        if self.views < 2 {
            return Err(invalid("views", self.views, "needs the reference and at least one source view"));
        }
        if self.numdepth < 2 {
            return Err(invalid("numdepth", self.numdepth, "needs at least 2 base hypotheses (default 192)"));
        }
        for (s, &d) in self.ndepths.iter().enumerate() {
            if d == 0 || d % 8 != 0 {
                return Err(invalid(
                    "ndepths",
                    format!("{:?}", self.ndepths),
                    format!("stage {} has {d} hypotheses; each stage needs a positive multiple of 8", s + 1),
                ));
            }
        }
        if self.ratios.iter().any(|r| !(r.is_finite() && *r > 0.0)) {
            return Err(invalid("ratios", format!("{:?}", self.ratios), "interval ratios must be positive"));
        }
        if !(self.interval_scale.is_finite() && self.interval_scale > 0.0) {
            return Err(invalid("interval_scale", self.interval_scale, "must be a positive number"));
        }
        match self.resolution {
            Resolution::MaxSize(m) if m < 64 => {
                return Err(invalid("max_size", m, "must be at least 64 pixels"));
            }
            Resolution::Exact(w, h) if w == 0 || h == 0 || w % 64 != 0 || h % 64 != 0 => {
                return Err(invalid(
                    "size",
                    format!("{w}x{h}"),
                    "both sides must be positive multiples of 64",
                ));
            }
            Resolution::Pad { max_size: Some(m) } if m < 64 => {
                return Err(invalid("max_size", m, "must be at least 64 pixels"));
            }
            _ => {}
        }
        if !(self.temperature.is_finite() && self.temperature > 0.0) {
            return Err(invalid("temperature", self.temperature, "must be positive (default 0.01)"));
        }
        Ok(())
    }
}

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
}

/// A stage's depth and confidence at the stage's resolution.
#[derive(Debug, Clone)]
pub struct StageOutput {
    pub depth: Array2<f32>,
    pub confidence: Array2<f32>,
}

/// Seconds spent in each part of an estimate.
#[derive(Debug, Clone, Default)]
pub struct Timings {
    pub features: f64,
    pub warp: f64,
    pub pair_graphs: f64,
    pub regularisation: f64,
    pub refine: f64,
    pub total: f64,
}

/// The depth of one reference view.
#[derive(Debug, Clone)]
pub struct DepthEstimate {
    /// Refined depth at the network size `[H, W]` (cropped when padded).
    pub depth: Array2<f32>,
    /// Camera of `depth`.
    pub camera: Camera,
    /// Per-stage outputs, coarse to fine.
    pub stages: Vec<StageOutput>,
    pub range: BaseRange,
    pub reference: usize,
    pub timings: Timings,
}

impl DepthEstimate {
    /// Stage `s` confidence resized (nearest) to the refined depth's grid.
    pub fn confidence_full(&self, s: usize) -> Array2<f32> {
        let (h, w) = self.depth.dim();
        let c = &self.stages[s].confidence;
        let (ch, cw) = c.dim();
        Array2::from_shape_fn((h, w), |(y, x)| c[[(y * ch / h).min(ch - 1), (x * cw / w).min(cw - 1)]])
    }
}

/// How the engine runs, beyond [`EngineOptions`]: ONNX Runtime session settings and which graphs
/// it uses. [`Engine::new`] takes [`Tuning::from_env`].
#[derive(Debug, Clone, Copy)]
pub struct Tuning {
    /// Session settings (the thread count comes from [`EngineOptions::threads`]).
    pub session: SessionOptions,
    /// Use the per-pair graphs (`feature`, `stageN_pair`, `stageN_reg`) even when the export has
    /// the fused variants of [`crate::io::models::FAST_GRAPHS`].
    pub legacy_graphs: bool,
    /// Largest `images x height x width` (half resolution) per call of the feature network's
    /// tail (0: all pairs' references, then all sources, in one call each). The feature network
    /// dominates the memory at large sizes; its cost per image barely depends on the batch.
    pub feature_pixels: usize,
    /// Largest slab of a cost volume held at once, in bytes: the first layer of each stage's
    /// 3D U-Net and the engine's part after the U-Net run over slabs of hypotheses of this size
    /// (one slab at small sizes), so the whole cost volume never is in memory.
    pub cost_slab_bytes: usize,
    /// Largest number of full-resolution pixels per call of the refinement network (it runs on
    /// bands of rows; one band at 640x512).
    pub refine_pixels: usize,
    /// Trade time for peak memory (`None`: when the network input exceeds [`LEAN_PIXELS`]):
    /// glibc returns freed blocks of 1 MiB or more to the system at once (see
    /// [`crate::onnx::runtime::release_large_frees`]; the engine frees volumes of many sizes per view,
    /// which glibc's adaptive threshold would otherwise keep in its heaps), and the shared arena
    /// returns its free regions after the last call of each run of calls of one graph (see
    /// `Engine::run_options`). Pages are then faulted in again, which costs system time.
    pub lean_memory: Option<bool>,
    /// Run the feature network and each 3D U-Net's first layer with the engine's own kernels
    /// ([`crate::native::feature_net`], [`crate::native::conv`]) when the export has `kernel_weights` and the
    /// CPU has AVX-512; otherwise (or `false`) through their ONNX graphs.
    pub native_kernels: bool,
}

/// An upper bound of the network pixels of problems at `resolution`.
fn max_pixels(resolution: Resolution) -> usize {
    match resolution {
        Resolution::Exact(w, h) => w as usize * h as usize,
        Resolution::MaxSize(m) | Resolution::Pad { max_size: Some(m) } => m as usize * m as usize,
        Resolution::Pad { max_size: None } => usize::MAX,
    }
}

/// Network inputs above this many pixels run with [`Tuning::lean_memory`] by default (640x512 is
/// 0.33 M, the DTU evaluation's 1536x1152 1.77 M).
pub const LEAN_PIXELS: usize = 1 << 20;

/// Rows of context above and below each band of the refinement (its receptive field reaches
/// 8 rows; even, so the half-resolution depth stays aligned).
pub const REFINE_MARGIN: usize = 16;

/// Default [`Tuning::feature_pixels`]: one half-resolution image at 640x512 (smaller batches
/// measured faster as well as lighter: less memory traffic per call).
pub const DEFAULT_FEATURE_PIXELS: usize = 320 * 256;

impl Default for Tuning {
    fn default() -> Self {
        Self {
            session: SessionOptions::default(),
            legacy_graphs: false,
            feature_pixels: DEFAULT_FEATURE_PIXELS,
            cost_slab_bytes: 64 << 20,
            refine_pixels: 1 << 19,
            lean_memory: None,
            native_kernels: true,
        }
    }
}

impl Tuning {
    /// The defaults, overridden by `CDSMVS_ORT_SPIN=1`, `CDSMVS_ORT_ARENA=1`,
    /// `CDSMVS_ORT_SHARED_ARENA=0`, `CDSMVS_ORT_LEVEL=2`, `CDSMVS_LEGACY_GRAPHS=1` and
    /// `CDSMVS_FEATURE_PIXELS=N`, `CDSMVS_COST_SLAB_MB=N`, `CDSMVS_REFINE_PIXELS=N` and
    /// `CDSMVS_LEAN_MEMORY=0|1`, `CDSMVS_NATIVE=0` (for
    /// experiments and benchmarks).
    pub fn from_env() -> Self {
        let flag = |k: &str| std::env::var(k).ok().map(|v| v == "1" || v.eq_ignore_ascii_case("true"));
        let mut t = Self::default();
        if let Some(v) = flag("CDSMVS_ORT_SPIN") {
            t.session.spinning = v;
        }
        if let Some(v) = flag("CDSMVS_ORT_ARENA") {
            t.session.memory_arena = v;
        }
        if let Some(v) = flag("CDSMVS_ORT_SHARED_ARENA") {
            t.session.shared_arena = v;
        }
        if let Ok(v) = std::env::var("CDSMVS_ORT_LEVEL") {
            t.session.full_optimisation = v.trim() != "2";
        }
        if let Some(v) = flag("CDSMVS_LEAN_MEMORY") {
            t.lean_memory = Some(v);
        }
        if let Some(v) = flag("CDSMVS_NATIVE") {
            t.native_kernels = v;
        }
        if let Some(v) = flag("CDSMVS_LEGACY_GRAPHS") {
            t.legacy_graphs = v;
        }
        if let Some(n) = std::env::var("CDSMVS_FEATURE_PIXELS").ok().and_then(|v| v.trim().parse().ok()) {
            t.feature_pixels = n;
        }
        if let Some(n) =
            std::env::var("CDSMVS_COST_SLAB_MB").ok().and_then(|v| v.trim().parse::<usize>().ok())
        {
            t.cost_slab_bytes = n << 20;
        }
        if let Some(n) = std::env::var("CDSMVS_REFINE_PIXELS").ok().and_then(|v| v.trim().parse().ok()) {
            t.refine_pixels = n;
        }
        t
    }
}

/// The per-pair graphs of every export.
struct LegacyGraphs {
    feature: Mutex<Session>,
    pair: [Mutex<Session>; 3],
    reg: [Mutex<Session>; 3],
}

/// The fused variants (see [`crate::io::models::FAST_GRAPHS`]).
struct FastGraphs {
    feature_stem: Mutex<Session>,
    feature_tail: Mutex<Session>,
    vis: [Mutex<Session>; 3],
    conv0: [Mutex<Session>; 3],
    cost_rest: [Mutex<Session>; 3],
}

enum StageGraphs {
    Legacy(Box<LegacyGraphs>),
    Fast(Box<FastGraphs>),
}

struct Graphs {
    stages: StageGraphs,
    refine: Mutex<Session>,
    native: Option<Box<Native>>,
}

/// The weights of the native kernels (see [`Tuning::native_kernels`]).
struct Native {
    features: FeatureNet,
    conv0: [ConvWeights; 3],
    vis: [VisNet; 3],
    refine: RefineNet,
    /// The 3D U-Nets' bodies (`stageN_cost_rest`), where kernel_weights holds them.
    body: Option<[cost_body::Body; 3]>,
}

impl Native {
    /// Run `kernel_weights` (a graph without inputs) and check what it returns.
    fn load(env: &ort::environment::Environment, models: &ModelSet, so: SessionOptions) -> Result<Self> {
        let path = models.graph_path("kernel_weights")?;
        let map = graph_constants(env, &path, so)?;
        let features = FeatureNet::from_tensors(&map)?;
        let conv0 = [conv0_weights(&map, 1)?, conv0_weights(&map, 2)?, conv0_weights(&map, 3)?];
        for (s, w) in conv0.iter().enumerate() {
            if w.cin != 3 * models.manifest.channels[s] {
                return Err(Error::Model(format!(
                    "{}: stage{}.conv0 takes {} channels, not {}",
                    path.display(),
                    s + 1,
                    w.cin / 3,
                    models.manifest.channels[s]
                )));
            }
        }
        let vis = [VisNet::load(&map, 1)?, VisNet::load(&map, 2)?, VisNet::load(&map, 3)?];
        let body = match (1..=3).map(|s| cost_body::Body::load(&map, s)).collect::<Result<Vec<_>>>() {
            Ok(b) => b.try_into().ok(),
            Err(e) => {
                tracing::warn!(
                    error = %e,
                    "the cost body runs in ONNX Runtime (re-export the models for its native kernels)"
                );
                None
            }
        };
        Ok(Self { features, conv0, vis, refine: RefineNet::load(&map)?, body })
    }
}

/// One stage's features of a view, laid out for the fused kernels.
#[derive(Default)]
struct StageFeatures {
    size: (usize, usize),
    /// Per pair, the reference's features `[H * W][C]`.
    refs: Vec<AlignedVec>,
    /// Per pair, the source's padded pixel-major features.
    srcs: Vec<PaddedPixels>,
    /// `|NC|` of the reference copies, `[P][H * W]`.
    curvature: Vec<f32>,
}

/// CDS-MVSNet on ONNX Runtime. Cheap to share across threads; graph calls are serialised.
pub struct Engine {
    options: EngineOptions,
    tuning: Tuning,
    models: ModelSet,
    graphs: Graphs,
    /// Run options: plain, and with the shared arena's shrinkage (see [`Engine::run_options`]).
    run_options: [RunOptions; 2],
    /// The native kernels' buffers, kept from one estimate to the next unless running lean
    /// (fresh buffers would be fresh pages, faulted in again for every view).
    scratch: Pool,
}

fn ort_err(what: &str) -> impl Fn(ort::Error) -> Error + '_ {
    move |e| Error::Runtime(format!("{what}: {e}"))
}

fn lock(m: &Mutex<Session>) -> std::sync::MutexGuard<'_, Session> {
    // A poisoned lock only means another thread panicked mid-call; the session itself is intact.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn stage_projection(cam: &Camera, f: f64) -> Matrix4<f64> {
    cam.scaled(f, f).projection()
}

/// Feature graph outputs for one batch: per stage `(features [N,C,H,W], curvature [N,1,H,W])`.
type FeatureMaps = Vec<(Array4<f32>, Array4<f32>)>;

impl Engine {
    /// Load ONNX Runtime and open the graphs of `models` the engine uses, tuned by
    /// [`Tuning::from_env`].
    pub fn new(models: ModelSet, options: EngineOptions) -> Result<Self> {
        Self::with_tuning(models, options, Tuning::from_env())
    }

    /// [`Engine::new`] with explicit [`Tuning`].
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
        let env = environment(options.ort_library.as_deref())?;
        if tuning.lean_memory.unwrap_or(max_pixels(options.resolution) > LEAN_PIXELS) {
            crate::onnx::runtime::release_large_frees(1 << 20);
        }
        let so = SessionOptions { threads: options.threads, ..tuning.session };
        let open = |key: &str| -> Result<Mutex<Session>> {
            Ok(Mutex::new(open_session(env, &models.graph_path(key)?, so)?))
        };
        let stages = if models.has_fast_graphs() && !tuning.legacy_graphs {
            StageGraphs::Fast(Box::new(FastGraphs {
                feature_stem: open("feature_stem")?,
                feature_tail: open("feature_tail")?,
                vis: [open("stage1_vis")?, open("stage2_vis")?, open("stage3_vis")?],
                conv0: [open("stage1_conv0")?, open("stage2_conv0")?, open("stage3_conv0")?],
                cost_rest: [open("stage1_cost_rest")?, open("stage2_cost_rest")?, open("stage3_cost_rest")?],
            }))
        } else {
            if !tuning.legacy_graphs {
                tracing::info!(
                    models = %models.dir.display(),
                    "the export lacks the fused graphs; using the slower per-pair graphs (re-export to get them)"
                );
            }
            StageGraphs::Legacy(Box::new(LegacyGraphs {
                feature: open("feature")?,
                pair: [open("stage1_pair")?, open("stage2_pair")?, open("stage3_pair")?],
                reg: [open("stage1_reg")?, open("stage2_reg")?, open("stage3_reg")?],
            }))
        };
        // The fused path runs the refinement's residual alone, in bands of rows.
        let refine = open(if matches!(stages, StageGraphs::Fast(_)) { "refine_res" } else { "refine" })?;
        let native = if matches!(stages, StageGraphs::Fast(_))
            && tuning.native_kernels
            && models.has_graph("kernel_weights")
            && crate::native::conv::native_available()
        {
            match Native::load(env, &models, so) {
                Ok(n) => Some(Box::new(n)),
                Err(e) => {
                    // An export from before a kernel gained its weights: the graphs still work.
                    tracing::warn!("not using the native kernels ({e}); re-export the models to get them");
                    None
                }
            }
        } else {
            None
        };
        let graphs = Graphs { stages, refine, native };
        let plain = RunOptions::new().map_err(ort_err("run options"))?;
        let mut shrink = RunOptions::new().map_err(ort_err("run options"))?;
        if tuning.session.shared_arena {
            shrink.set("memory.enable_memory_arena_shrinkage", "cpu:0").map_err(ort_err("run options"))?;
        }
        Ok(Self { options, tuning, models, graphs, run_options: [plain, shrink], scratch: Pool::default() })
    }

    /// Options for a graph call; `last` marks the last call of a run of calls of one graph (the
    /// feature tails of a view, the slabs of a stage, the bands of the refinement): after it the
    /// shared arena returns its free regions to the system, so buffers sized for one graph do not
    /// linger while the next graph, of other sizes, allocates its own (repeated calls of one graph
    /// still reuse theirs without faulting pages in again).
    fn run_options(&self, last: bool) -> &RunOptions {
        &self.run_options[usize::from(last)]
    }

    /// Whether a problem of `pixels` network pixels runs lean (see [`Tuning::lean_memory`]).
    fn lean(&self, pixels: usize) -> bool {
        self.tuning.lean_memory.unwrap_or(pixels > LEAN_PIXELS)
    }

    /// The tuning the engine was opened with.
    pub fn tuning(&self) -> &Tuning {
        &self.tuning
    }

    /// Whether the engine runs its native kernels (see [`Tuning::native_kernels`]).
    pub fn uses_native_kernels(&self) -> bool {
        self.graphs.native.is_some()
    }

    /// Whether the fused graph variants are in use.
    pub fn uses_fast_graphs(&self) -> bool {
        matches!(self.graphs.stages, StageGraphs::Fast(_))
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
    pub fn problem_cached(
        &self,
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
        let range = BaseRange::from(&range, self.options.numdepth, self.options.interval_scale)?;
        let sources: Vec<usize> = scene
            .pairs
            .get(reference)
            .map(|p| p.iter().map(|(i, _)| *i).take(self.options.views - 1).collect())
            .unwrap_or_default();
        if sources.is_empty() {
            return Err(Error::Scene(format!("view {} has no source views to match against", view.name)));
        }
        let mut indices = vec![reference];
        indices.extend(sources);
        let ref_view = &scene.views[reference];
        let (size, pad) = match self.options.resolution {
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
                    None => Arc::new(load_rgb8(&scene.views[i].image_path)?),
                };
                let (h0, w0, _) = rgb.dim();
                let img = resize_rgb8(&rgb, th, tw);
                let img = if pad { pad_to_multiple(&img, 64) } else { img };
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
        Ok(DepthProblem { images, cameras, range, reference, view_indices: indices, content_size })
    }

    fn run_features(
        &self,
        g: &LegacyGraphs,
        batch: &Array4<f32>,
        epipoles: &Array2<f32>,
    ) -> Result<FeatureMaps> {
        let mut sess = lock(&g.feature);
        let outputs = sess
            .run(ort::inputs![
                "image" => TensorRef::from_array_view(batch.view()).map_err(ort_err("feature input"))?,
                "epipole" => TensorRef::from_array_view(epipoles.view()).map_err(ort_err("feature input"))?,
            ])
            .map_err(ort_err("feature graph"))?;
        let mut maps = Vec::with_capacity(3);
        for s in 1..=3 {
            let f = to_array4(outputs[format!("feature{s}").as_str()].try_extract_array::<f32>(), "feature")?;
            let c =
                to_array4(outputs[format!("curvature{s}").as_str()].try_extract_array::<f32>(), "curvature")?;
            maps.push((f, c));
        }
        Ok(maps)
    }

    /// Stage `s`'s hypotheses `[D, hs, ws]` for an image of `image` (height, width), checked
    /// against the stage's feature size `(hs, ws)`.
    fn hypotheses(
        &self,
        range: &BaseRange,
        s: usize,
        prev: Option<ndarray::ArrayView2<'_, f32>>,
        (hh, ww): (usize, usize),
        (hs, ws): (usize, usize),
    ) -> Result<Array3<f32>> {
        let d = self.options.ndepths[s];
        let hyp = stage_hypotheses(range, s + 1, prev, d, self.options.ratios[s], hh, ww)?;
        if hyp.dim() != (d, hs, ws) {
            return Err(Error::Model(format!(
                "stage {} features are {hs}x{ws} but the hypotheses are {:?}; the graphs do not fit the engine",
                s + 1,
                hyp.dim()
            )));
        }
        Ok(hyp)
    }

    /// Stages 1-3 through the per-pair graphs (exports without the fused variants).
    fn stages_legacy(
        &self,
        g: &LegacyGraphs,
        problem: &DepthProblem,
        timings: &mut Timings,
    ) -> Result<Vec<StageOutput>> {
        let v = problem.images.len();
        let (_, hh, ww) = problem.images[0].dim();
        let (h, w) = (hh / 2, ww / 2);
        let npairs = v - 1;
        // Features of every pair in one batch: reference copies first, then the sources.
        let t = Instant::now();
        let halves: Vec<Array3<f32>> = problem.images.iter().map(downsample_nearest2).collect();
        let mut batch = Array4::<f32>::zeros((2 * npairs, 3, h, w));
        let mut epis = Array2::<f32>::zeros((2 * npairs, 3));
        for i in 0..npairs {
            let e = half_res_epipoles(&problem.cameras[0], &problem.cameras[i + 1]);
            batch.index_axis_mut(Axis(0), i).assign(&halves[0]);
            batch.index_axis_mut(Axis(0), npairs + i).assign(&halves[i + 1]);
            epis.row_mut(i).assign(&ndarray::arr1(&e.reference.to_f32()));
            epis.row_mut(npairs + i).assign(&ndarray::arr1(&e.source.to_f32()));
        }
        let feats = self.run_features(g, &batch, &epis)?;
        timings.features += t.elapsed().as_secs_f64();

        let range = problem.range;
        let mut stages: Vec<StageOutput> = Vec::with_capacity(3);
        let scales = [0.125, 0.25, 0.5];
        let ref_projections: Vec<Matrix4<f64>> =
            scales.iter().map(|&f| stage_projection(&problem.cameras[0], f)).collect();
        for s in 0..3 {
            let (fmap, cmap) = &feats[s];
            let (_, c, hs, ws) = fmap.dim();
            let d = self.options.ndepths[s];
            let prev = stages.last().map(|st| st.depth.view());
            let hyp = self.hypotheses(&range, s, prev, (hh, ww), (hs, ws))?;
            let n = c * d * hs * ws;
            let mut volume = vec![0f32; n];
            let mut vis_sum = vec![0f32; hs * ws];
            let mut warped = vec![0f32; n];
            let inv_ref = ref_projections[s].try_inverse().ok_or_else(|| {
                Error::Scene(format!("reference camera of view {} is singular", problem.reference))
            })?;
            for i in 0..npairs {
                let t = Instant::now();
                let src_proj = stage_projection(&problem.cameras[i + 1], scales[s]);
                let m = src_proj * inv_ref;
                let src = fmap.index_axis(Axis(0), npairs + i);
                warp_source(src, &m, hyp.view(), &mut warped)?;
                timings.warp += t.elapsed().as_secs_f64();

                let t = Instant::now();
                let ref_feat = fmap.slice(s![i..i + 1, .., .., ..]);
                let ref_curv = cmap.slice(s![i..i + 1, .., .., ..]);
                let mut sess = lock(&g.pair[s]);
                let outputs = sess
                    .run(ort::inputs![
                        "ref_feature" => TensorRef::from_array_view(ref_feat).map_err(ort_err("pair input"))?,
                        "warped" => TensorRef::from_array_view(([1usize, c, d, hs, ws], &warped[..]))
                            .map_err(ort_err("pair input"))?,
                        "ref_curvature" => TensorRef::from_array_view(ref_curv).map_err(ort_err("pair input"))?,
                    ])
                    .map_err(ort_err("pair graph"))?;
                let (_, weighted) =
                    outputs["weighted"].try_extract_tensor::<f32>().map_err(ort_err("pair output"))?;
                let (_, vis) = outputs["vis"].try_extract_tensor::<f32>().map_err(ort_err("pair output"))?;
                if weighted.len() != n || vis.len() != hs * ws {
                    return Err(Error::Model(format!(
                        "stage {} pair graph returned unexpected sizes",
                        s + 1
                    )));
                }
                volume.par_chunks_mut(1 << 16).zip(weighted.par_chunks(1 << 16)).for_each(|(a, b)| {
                    for (x, y) in a.iter_mut().zip(b) {
                        *x += *y;
                    }
                });
                for (x, y) in vis_sum.iter_mut().zip(vis) {
                    *x += *y;
                }
                timings.pair_graphs += t.elapsed().as_secs_f64();
            }
            drop(warped);

            let t = Instant::now();
            let mut sess = lock(&g.reg[s]);
            let outputs = sess
                .run(ort::inputs![
                    "volume" => TensorRef::from_array_view(([1usize, c, d, hs, ws], &volume[..]))
                        .map_err(ort_err("regularisation input"))?,
                    "vis_sum" => TensorRef::from_array_view(([1usize, 1, hs, ws], &vis_sum[..]))
                        .map_err(ort_err("regularisation input"))?,
                    "hypotheses" => TensorRef::from_array_view(([1usize, d, hs, ws], hyp.as_slice().unwrap_or(&[])))
                        .map_err(ort_err("regularisation input"))?,
                ])
                .map_err(ort_err("regularisation graph"))?;
            let depth = to_array2(outputs["depth"].try_extract_array::<f32>(), hs, ws, "depth")?;
            let confidence =
                to_array2(outputs["confidence"].try_extract_array::<f32>(), hs, ws, "confidence")?;
            timings.regularisation += t.elapsed().as_secs_f64();
            stages.push(StageOutput { depth, confidence });
        }

        Ok(stages)
    }

    /// `feature_stem` on `images` `[N, 3, h, w]`: the first layer's three branch maps.
    fn run_stem(&self, g: &FastGraphs, images: ndarray::ArrayView4<f32>) -> Result<Vec<DynValue>> {
        let mut sess = lock(&g.feature_stem);
        let mut outputs = sess
            .run(ort::inputs![
                "image" => TensorRef::from_array_view(images).map_err(ort_err("feature input"))?,
            ])
            .map_err(ort_err("feature stem graph"))?;
        (0..3)
            .map(|k| {
                outputs
                    .remove(format!("branch{k}"))
                    .ok_or_else(|| Error::Model(format!("feature stem graph has no output branch{k}")))
            })
            .collect()
    }

    /// `feature_tail` on `branches` (batch 1 shared by every epipole, or one per epipole) and
    /// `epipoles` `[N, 3]`; hands each stage's features `[N, C, Hs, Ws]` and curvatures
    /// `[N, 1, Hs, Ws]` to `take`.
    fn run_tail(
        &self,
        session: &Mutex<Session>,
        branches: &[DynValue],
        epipoles: ndarray::ArrayView2<f32>,
        last: bool,
        mut take: impl FnMut(usize, ndarray::ArrayView4<f32>, ndarray::ArrayView4<f32>),
    ) -> Result<()> {
        let n = epipoles.nrows();
        let mut sess = lock(session);
        let outputs = sess
            .run_with_options(
                ort::inputs![
                    "branch0" => &branches[0],
                    "branch1" => &branches[1],
                    "branch2" => &branches[2],
                    "epipole" => TensorRef::from_array_view(epipoles).map_err(ort_err("feature input"))?,
                ],
                self.run_options(last),
            )
            .map_err(ort_err("feature tail graph"))?;
        for s in 0..3 {
            let f =
                view4(outputs[format!("feature{}", s + 1).as_str()].try_extract_array::<f32>(), "feature")?;
            let c = view4(
                outputs[format!("curvature{}", s + 1).as_str()].try_extract_array::<f32>(),
                "curvature",
            )?;
            let (nn, _, hs, ws) = f.dim();
            if nn != n || c.dim() != (n, 1, hs, ws) {
                return Err(Error::Model(format!(
                    "feature graph returned {:?} features and {:?} curvatures for {n} images",
                    f.dim(),
                    c.dim()
                )));
            }
            take(s, f, c);
        }
        Ok(())
    }

    /// The feature network on every pair of the view, converted to the layouts the fused kernels
    /// read. The reference's first-layer branches are computed once (`feature_stem`) and shared by
    /// all its pairs; `feature_tail` then runs on at most [`Tuning::feature_pixels`] per call.
    fn features_fast(
        &self,
        g: &FastGraphs,
        problem: &DepthProblem,
        timings: &mut Timings,
    ) -> Result<Vec<StageFeatures>> {
        let t = Instant::now();
        let npairs = problem.images.len() - 1;
        let ref_half = downsample_nearest2(&problem.images[0]);
        let (_, h, w) = ref_half.dim();
        let epis: Vec<_> =
            (0..npairs).map(|i| half_res_epipoles(&problem.cameras[0], &problem.cameras[i + 1])).collect();
        let chunk = match self.tuning.feature_pixels {
            0 => npairs,
            px => (px / (h * w).max(1)).clamp(1, npairs),
        };
        let mut stages: Vec<StageFeatures> = (0..3).map(|_| StageFeatures::default()).collect();

        let lean = self.lean(4 * h * w);
        let ref_branches = self.run_stem(g, ref_half.view().insert_axis(Axis(0)))?;
        drop(ref_half);

        for first in (0..npairs).step_by(chunk) {
            let n = chunk.min(npairs - first);
            let ep = Array2::from_shape_fn((n, 3), |(j, k)| epis[first + j].reference.to_f32()[k]);
            self.run_tail(&g.feature_tail, &ref_branches, ep.view(), false, |s, f, c| {
                let st = &mut stages[s];
                st.size = (f.dim().2, f.dim().3);
                for j in 0..n {
                    st.refs.push(pixel_major(f.index_axis(Axis(0), j)));
                    st.curvature.extend(c.index_axis(Axis(0), j).iter().copied());
                }
            })?;
        }
        drop(ref_branches);
        for first in (0..npairs).step_by(chunk) {
            let n = chunk.min(npairs - first);
            let mut srcs = Array4::<f32>::zeros((n, 3, h, w));
            for j in 0..n {
                srcs.index_axis_mut(Axis(0), j).assign(&downsample_nearest2(&problem.images[first + j + 1]));
            }
            let branches = self.run_stem(g, srcs.view())?;
            drop(srcs);
            let ep = Array2::from_shape_fn((n, 3), |(j, k)| epis[first + j].source.to_f32()[k]);
            self.run_tail(&g.feature_tail, &branches, ep.view(), lean && first + n == npairs, |s, f, _| {
                for j in 0..n {
                    stages[s].srcs.push(PaddedPixels::from_chw(f.index_axis(Axis(0), j)));
                }
            })?;
        }
        timings.features += t.elapsed().as_secs_f64();
        tracing::debug!(seconds = t.elapsed().as_secs_f64(), "features");
        Ok(stages)
    }

    /// [`Engine::features_fast`] with the native feature network.
    fn features_native(
        &self,
        net: &FeatureNet,
        problem: &DepthProblem,
        timings: &mut Timings,
    ) -> Result<Vec<StageFeatures>> {
        let t = Instant::now();
        let npairs = problem.images.len() - 1;
        let epis: Vec<_> =
            (0..npairs).map(|i| half_res_epipoles(&problem.cameras[0], &problem.cameras[i + 1])).collect();
        let mut stages: Vec<StageFeatures> = (0..3).map(|_| StageFeatures::default()).collect();
        let pool = &self.scratch;
        // Unless running lean, the pairs' tails run side by side: their small layers leave a
        // core idle at each join, which the other pair's work fills.
        let lean = self.lean(problem.images[0].dim().1 * problem.images[0].dim().2);
        let each = |f: &(dyn Fn(usize) -> Result<Features> + Sync)| -> Result<Vec<Features>> {
            if lean {
                (0..npairs).map(f).collect()
            } else {
                (0..npairs).into_par_iter().map(f).collect()
            }
        };
        // The pixel-major copies outlive this step: from the pool (back after their stage)
        // unless lean, where a pool buffer would often be a larger one (+50 MB at 1536x1152).
        let stem = net.stem(nearest_half(&problem.images[0]), pool)?;
        let refs = each(&|i| net.tail(&stem, epis[i].reference.to_f32(), true, pool));
        stem.recycle(pool);
        for f in refs? {
            for (s, st) in stages.iter_mut().enumerate() {
                let p = &f.features[s];
                st.size = (p.h, p.w);
                let row = |ch, y| p.row(ch, y);
                st.refs.push(if lean {
                    pixel_major_rows(p.c, p.h, p.w, row)
                } else {
                    pixel_major_rows_in(pool, p.c, p.h, p.w, row)
                });
                st.curvature.extend(f.curvature[s].iter().copied());
            }
            f.recycle(pool);
        }
        let srcs = each(&|i| {
            let stem = net.stem(nearest_half(&problem.images[i + 1]), pool)?;
            let f = net.tail(&stem, epis[i].source.to_f32(), false, pool);
            stem.recycle(pool);
            f
        })?;
        for f in srcs {
            for (s, st) in stages.iter_mut().enumerate() {
                let p = &f.features[s];
                let row = |ch, y| p.row(ch, y);
                st.srcs.push(if lean {
                    PaddedPixels::from_rows(p.c, p.h, p.w, row)
                } else {
                    PaddedPixels::from_rows_in(pool, p.c, p.h, p.w, row)
                });
            }
            f.recycle(pool);
        }
        if lean {
            pool.clear();
        }
        timings.features += t.elapsed().as_secs_f64();
        tracing::debug!(seconds = t.elapsed().as_secs_f64(), "features (native)");

        Ok(stages)
    }

    /// Stages 1-3 through the fused graphs. Per stage the engine warps each source and forms its
    /// similarity entropy (one pass, nothing stored), runs the visibility network on all pairs,
    /// then accumulates the visibility-weighted cost volume slab by slab straight into the first
    /// layer of the 3D U-Net (`stageN_conv0`), runs the rest of the U-Net (`stageN_cost_rest`)
    /// and finishes it, the softmax, depth and confidence itself (`head`).
    fn stages_fast(
        &self,
        g: &FastGraphs,
        problem: &DepthProblem,
        timings: &mut Timings,
    ) -> Result<Vec<StageOutput>> {
        let (_, hh, ww) = problem.images[0].dim();
        let npairs = problem.images.len() - 1;
        let lean = self.lean(hh * ww);
        let feats = match &self.graphs.native {
            Some(n) => self.features_native(&n.features, problem, timings)?,
            None => self.features_fast(g, problem, timings)?,
        };
        let range = problem.range;
        let scales = [0.125, 0.25, 0.5];
        let mut stages: Vec<StageOutput> = Vec::with_capacity(3);
        // Slabs and U-Net inputs of the stages, reused (same sizes recur from slab to slab).
        let pool = &self.scratch;
        for (s, mut sf) in feats.into_iter().enumerate() {
            let t = Instant::now();
            let (hs, ws) = sf.size;
            let hw = hs * ws;
            let c = sf.srcs.first().map_or(0, |p| p.dim().0);
            let d = self.options.ndepths[s];
            let prev = stages.last().map(|st| st.depth.view());
            let hyp = self.hypotheses(&range, s, prev, (hh, ww), (hs, ws))?;
            let ref_proj = stage_projection(&problem.cameras[0], scales[s]);
            let inv_ref = ref_proj.try_inverse().ok_or_else(|| {
                Error::Scene(format!("reference camera of view {} is singular", problem.reference))
            })?;
            let mats: Vec<WarpMatrix> = (0..npairs)
                .map(|i| {
                    WarpMatrix::from_matrix(&(stage_projection(&problem.cameras[i + 1], scales[s]) * inv_ref))
                })
                .collect();
            let mut entropy = vec![0f32; npairs * hw];
            for (i, e) in entropy.chunks_mut(hw).enumerate() {
                pair_entropy(&sf.srcs[i], &sf.refs[i], &mats[i], hyp.view(), e)?;
            }
            timings.warp += t.elapsed().as_secs_f64();

            let t = Instant::now();
            // All pairs in one call, or one pair per call when running lean (the visibility
            // network's 16-channel maps at the stage's resolution are sizeable).
            let per_call = if lean { 1 } else { npairs };
            let mut vis: Vec<f32> = Vec::with_capacity(npairs * hw);
            if let Some(native) = &self.graphs.native {
                for i in 0..npairs {
                    let (e, c) = (&entropy[i * hw..(i + 1) * hw], &sf.curvature[i * hw..(i + 1) * hw]);
                    vis.extend(native.vis[s].run(e, c, hs, ws, pool)?);
                }
            } else {
                for first in (0..npairs).step_by(per_call) {
                    let n = per_call.min(npairs - first);
                    let mut sess = lock(&g.vis[s]);
                    let outputs = sess
                        .run_with_options(
                            ort::inputs![
                                "entropy" => TensorRef::from_array_view(
                                    ([n, 1, hs, ws], &entropy[first * hw..(first + n) * hw]),
                                )
                                .map_err(ort_err("visibility input"))?,
                                "ref_curvature" => TensorRef::from_array_view(
                                    ([n, 1, hs, ws], &sf.curvature[first * hw..(first + n) * hw]),
                                )
                                .map_err(ort_err("visibility input"))?,
                            ],
                            self.run_options(lean && first + n == npairs),
                        )
                        .map_err(ort_err("visibility graph"))?;
                    let (_, v) =
                        outputs["vis"].try_extract_tensor::<f32>().map_err(ort_err("visibility output"))?;
                    if v.len() != n * hw {
                        return Err(Error::Model(format!(
                            "stage {} visibility graph returned {} values",
                            s + 1,
                            v.len()
                        )));
                    }
                    vis.extend_from_slice(v);
                }
            }
            drop(entropy);
            timings.pair_graphs += t.elapsed().as_secs_f64();

            let t = Instant::now();
            // weights_i = ref_i * vis_i / (sum_j vis_j + 1e-6), in place of the reference features.
            let mut inv = vis[..hw].to_vec();
            for i in 1..npairs {
                for (a, b) in inv.iter_mut().zip(&vis[i * hw..(i + 1) * hw]) {
                    *a += *b;
                }
            }
            for a in inv.iter_mut() {
                *a = 1.0 / (*a + 1e-6);
            }
            for (i, r) in sf.refs.iter_mut().enumerate() {
                let vi = &vis[i * hw..(i + 1) * hw];
                r.par_chunks_mut(c * ws).enumerate().for_each(|(y, row)| {
                    for (x, px) in row.chunks_exact_mut(c).enumerate() {
                        let p = y * ws + x;
                        let k = vi[p] * inv[p];
                        for v in px {
                            *v *= k;
                        }
                    }
                });
            }
            let sources: Vec<CostSource<'_>> = (0..npairs)
                .map(|i| CostSource { src: &sf.srcs[i], m: mats[i], weights: &sf.refs[i] })
                .collect();
            // conv0 slab by slab: each slab of the cost volume, with one hypothesis of context
            // on either side, is accumulated, convolved and dropped, so only conv0's output
            // (8 channels) is ever whole.
            let slab = (self.tuning.cost_slab_bytes / (c * hw * 4).max(1)).saturating_sub(2).clamp(1, d);
            // Every value is written by the slabs below.
            let mut skip = pool.dirty(8 * d * hw);
            let mut halo: Vec<f32> = Vec::new();
            let mut t_conv0 = 0f64;
            for k0 in (0..d).step_by(slab) {
                let k1 = (k0 + slab).min(d);
                let n = k1 - k0 + 2;
                // Slice j of the slab holds hypothesis k0 - 1 + j (zeros outside 0..d).
                let fresh = if k0 == 0 { 0 } else { k0 + 1 };
                let end = (k1 + 1).min(d);
                if let Some(native) = &self.graphs.native {
                    let layout = SlabLayout::new(c, n, hs, ws);
                    let mut buf = pool.dirty(layout.len());
                    let keep = halo.len() / layout.slice_len();
                    layout.clear_unwritten(&mut buf, fresh + 1 - k0..end + 1 - k0, keep);
                    buf[..halo.len()].copy_from_slice(&halo);
                    accumulate_cost_padded(
                        &sources,
                        hyp.view(),
                        fresh..end,
                        &mut buf,
                        layout,
                        fresh + 1 - k0,
                    )?;
                    halo.clear();
                    halo.extend_from_slice(&buf[(n - 2) * layout.slice_len()..]);
                    let tc = Instant::now();
                    conv0_slab(&native.conv0[s], &buf, layout, &mut skip, d, k0)?;
                    pool.put(buf);
                    t_conv0 += tc.elapsed().as_secs_f64();
                    continue;
                }
                let mut buf = vec![0f32; c * n * hw];
                if k0 > 0 {
                    for (ch, h2) in halo.chunks(2 * hw).enumerate() {
                        buf[ch * n * hw..ch * n * hw + 2 * hw].copy_from_slice(h2);
                    }
                }
                accumulate_cost_slices(&sources, hyp.view(), fresh..end, &mut buf, n, fresh + 1 - k0)?;
                halo.clear();
                for ch in 0..c {
                    halo.extend_from_slice(&buf[(ch * n + n - 2) * hw..(ch * n + n) * hw]);
                }
                let tc = Instant::now();
                let mut sess = lock(&g.conv0[s]);
                let outputs = sess
                    .run_with_options(
                        ort::inputs![
                            "cost" => TensorRef::from_array_view(([1usize, c, n, hs, ws], &buf[..]))
                                .map_err(ort_err("regularisation input"))?,
                        ],
                        self.run_options(lean && k1 == d),
                    )
                    .map_err(ort_err("regularisation graph"))?;
                let (_, out) =
                    outputs["skip"].try_extract_tensor::<f32>().map_err(ort_err("regularisation output"))?;
                let m = k1 - k0;
                if out.len() != 8 * m * hw {
                    return Err(Error::Model(format!("stage {} conv0 returned {} values", s + 1, out.len())));
                }
                for (co, o) in out.chunks(m * hw).enumerate() {
                    skip[(co * d + k0) * hw..(co * d + k1) * hw].copy_from_slice(o);
                }
                t_conv0 += tc.elapsed().as_secs_f64();
            }
            // The slab buffers would sit idle through the rest of the U-Net.
            if lean {
                pool.clear();
            }
            drop(halo);
            drop(sources);
            // Fresh feature buffers each view were a third of the page faults at 640x512; lean
            // runs free them before the rest of the U-Net instead.
            if lean {
                drop(sf);
            } else {
                sf.refs.into_iter().for_each(|r| r.recycle(pool));
                sf.srcs.into_iter().for_each(|p| p.recycle(pool));
            }
            timings.warp += t.elapsed().as_secs_f64() - t_conv0;
            timings.regularisation += t_conv0;

            let t = Instant::now();
            let chunk = (self.tuning.cost_slab_bytes / ((hs + 2) * (ws + 2) * 32)).saturating_sub(2).max(1);
            let native_body = self.graphs.native.as_ref().and_then(|n| n.body.as_ref());
            let (logits, th): (Vec<f32>, Instant) = if let Some(body) = native_body {
                let coarse = body[s].coarse(&skip, (d, hs, ws), pool)?;
                let th = Instant::now();
                let l = head::logits(&skip, &coarse, d, hs, ws, &body[s].head, chunk, pool)?;
                pool.put(coarse);
                (l, th)
            } else {
                let mut sess = lock(&g.cost_rest[s]);
                let outputs = sess
                    .run_with_options(
                        ort::inputs![
                            "skip" => TensorRef::from_array_view(([1usize, 8, d, hs, ws], &skip[..]))
                                .map_err(ort_err("regularisation input"))?,
                        ],
                        self.run_options(lean),
                    )
                    .map_err(ort_err("regularisation graph"))?;
                let tensor = |name: &str| {
                    outputs[name]
                        .try_extract_tensor::<f32>()
                        .map(|(_, v)| v)
                        .map_err(ort_err("regularisation output"))
                };
                let weights = head::HeadWeights::from_flat(tensor("head")?)?;
                let th = Instant::now();
                (head::logits(&skip, tensor("coarse")?, d, hs, ws, &weights, chunk, pool)?, th)
            };
            tracing::debug!(
                stage = s + 1,
                conv0 = t_conv0,
                rest = (th - t).as_secs_f64(),
                head = th.elapsed().as_secs_f64(),
                "regularisation"
            );
            pool.put(skip);
            let hyp_std = hyp.as_standard_layout();
            let (depth, confidence) =
                depth_and_confidence(&logits, hyp_std.as_slice().unwrap_or(&[]), d, hs, ws)?;
            timings.regularisation += t.elapsed().as_secs_f64();
            tracing::debug!(
                stage = s + 1,
                warp = timings.warp,
                regularisation = timings.regularisation,
                "stage done"
            );
            stages.push(StageOutput { depth, confidence });
        }
        Ok(stages)
    }

    /// Spec section 5 with `refine_res`: the residual on bands of at most
    /// [`Tuning::refine_pixels`] (plus a margin of [`REFINE_MARGIN`] rows on each side, wider than
    /// the residual network's receptive field, so each band's rows are exact), then
    /// `((up2(n) + res) / 10 * (dmax' - dmin') + dmin') * interval` with the bilinear
    /// (align_corners=True) upsampling over the whole image.
    fn refine_banded(
        &self,
        problem: &DepthProblem,
        depth: &Array2<f32>,
        dr: [f32; 3],
    ) -> Result<Array2<f32>> {
        let image = &problem.images[0];
        let (_, hh, ww) = image.dim();
        let (h, w) = depth.dim();
        if (2 * h, 2 * w) != (hh, ww) {
            return Err(Error::Shape(format!("stage 3 depth is {h}x{w} for a {hh}x{ww} image")));
        }
        let rows = (self.tuning.refine_pixels / ww.max(1)).max(2 * REFINE_MARGIN) / 2 * 2;
        let mut res = Array2::<f32>::zeros((hh, ww));
        let pool = &self.scratch;
        let mut sess = lock(&self.graphs.refine);
        for y0 in (0..hh).step_by(rows) {
            let y1 = (y0 + rows).min(hh);
            let (ya, yb) = (y0.saturating_sub(REFINE_MARGIN), (y1 + REFINE_MARGIN).min(hh));
            let img = image.slice(s![.., ya..yb, ..]).insert_axis(Axis(0));
            let img = img.as_standard_layout();
            let dep = depth.slice(s![ya / 2..yb / 2, ..]).insert_axis(Axis(0));
            let dep = dep.as_standard_layout();
            if let Some(native) = &self.graphs.native {
                let (im, de) = (img.as_slice().unwrap_or(&[]), dep.as_slice().unwrap_or(&[]));
                let band = native.refine.residual(im, de, (yb - ya, ww), dr, pool)?;
                let band = ndarray::ArrayView2::from_shape((yb - ya, ww), &band)
                    .map_err(|e| Error::Shape(format!("refine residual: {e}")))?;
                res.slice_mut(s![y0..y1, ..]).assign(&band.slice(s![y0 - ya..y1 - ya, ..]));
                continue;
            }
            let outputs = sess
                .run_with_options(
                    ort::inputs![
                        "image" => TensorRef::from_array_view(img.view()).map_err(ort_err("refine input"))?,
                        "depth" => TensorRef::from_array_view(dep.view()).map_err(ort_err("refine input"))?,
                        "depth_range" => TensorRef::from_array_view(([1usize, 3], &dr[..]))
                            .map_err(ort_err("refine input"))?,
                    ],
                    self.run_options(self.lean(hh * ww) && y1 == hh),
                )
                .map_err(ort_err("refine graph"))?;
            let band = to_array2(outputs["res"].try_extract_array::<f32>(), yb - ya, ww, "refine residual")?;
            res.slice_mut(s![y0..y1, ..]).assign(&band.slice(s![y0 - ya..y1 - ya, ..]));
        }
        drop(sess);
        if self.lean(hh * ww) {
            pool.clear();
        }
        // n = (depth / iv - dmin') / (dmax' - dmin') * 10 at half resolution, in torch's order.
        let [dmin, dmax, iv] = dr;
        let (lo, hi) = (dmin / iv, dmax / iv);
        let n = depth.mapv(|d| (d / iv - lo) / (hi - lo) * 10.0);
        let sy = if hh > 1 { (h - 1) as f32 / (hh - 1) as f32 } else { 0.0 };
        let sx = if ww > 1 { (w - 1) as f32 / (ww - 1) as f32 } else { 0.0 };
        let cols: Vec<(usize, usize, f32)> = (0..ww)
            .map(|x| {
                let fx = x as f32 * sx;
                let x0 = (fx.floor() as usize).min(w - 1);
                (x0, (x0 + 1).min(w - 1), fx - x0 as f32)
            })
            .collect();
        let mut out = res;
        out.axis_iter_mut(Axis(0)).into_par_iter().enumerate().for_each(|(y, mut row)| {
            let fy = y as f32 * sy;
            let y0 = (fy.floor() as usize).min(h - 1);
            let (y1, ly) = ((y0 + 1).min(h - 1), fy - y0 as f32);
            for (v, &(x0, x1, lx)) in row.iter_mut().zip(&cols) {
                let top = n[[y0, x0]] * (1.0 - lx) + n[[y0, x1]] * lx;
                let bot = n[[y1, x0]] * (1.0 - lx) + n[[y1, x1]] * lx;
                let up = top * (1.0 - ly) + bot * ly;
                *v = ((up + *v) / 10.0 * (hi - lo) + lo) * iv;
            }
        });
        Ok(out)
    }

    /// Estimate the depth of `problem`'s reference view.
    pub fn estimate(&self, problem: &DepthProblem) -> Result<DepthEstimate> {
        let t_all = Instant::now();
        let mut timings = Timings::default();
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
        let stages = match &self.graphs.stages {
            StageGraphs::Legacy(g) => self.stages_legacy(g, problem, &mut timings)?,
            StageGraphs::Fast(g) => self.stages_fast(g, problem, &mut timings)?,
        };
        let range = problem.range;

        let t = Instant::now();
        let image = problem.images[0].view().insert_axis(Axis(0));
        let stage3 = stages[2].depth.view().insert_axis(Axis(0));
        let dr = [range.min_f32(), range.max_f32(), range.hypothesis_interval()];
        let refined = if matches!(self.graphs.stages, StageGraphs::Fast(_)) {
            self.refine_banded(problem, &stages[2].depth, dr)?
        } else {
            let mut sess = lock(&self.graphs.refine);
            let outputs = sess
                .run(ort::inputs![
                    "image" => TensorRef::from_array_view(image).map_err(ort_err("refine input"))?,
                    "depth" => TensorRef::from_array_view(stage3).map_err(ort_err("refine input"))?,
                    "depth_range" => TensorRef::from_array_view(([1usize, 3], &dr[..])).map_err(ort_err("refine input"))?,
                ])
                .map_err(ort_err("refine graph"))?;
            to_array2(outputs["refined"].try_extract_array::<f32>(), hh, ww, "refined depth")?
        };
        timings.refine += t.elapsed().as_secs_f64();

        let (depth, stages) = match problem.content_size {
            Some((cw, ch)) => {
                let crop = |a: &Array2<f32>, f: usize| {
                    a.slice(s![..ch.div_ceil(f).min(a.nrows()), ..cw.div_ceil(f).min(a.ncols())]).to_owned()
                };
                let st = stages
                    .iter()
                    .zip([8usize, 4, 2])
                    .map(|(o, f)| StageOutput {
                        depth: crop(&o.depth, f),
                        confidence: crop(&o.confidence, f),
                    })
                    .collect();
                (crop(&refined, 1), st)
            }
            None => (refined, stages),
        };
        timings.total = t_all.elapsed().as_secs_f64();
        tracing::debug!(
            view = problem.reference,
            features = timings.features,
            warp = timings.warp,
            visibility = timings.pair_graphs,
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
}

fn view4<'a>(r: ort::Result<ArrayViewD<'a, f32>>, what: &str) -> Result<ndarray::ArrayView4<'a, f32>> {
    let a = r.map_err(|e| Error::Runtime(format!("{what} output: {e}")))?;
    a.into_dimensionality::<ndarray::Ix4>()
        .map_err(|e| Error::Model(format!("{what} output has an unexpected shape: {e}")))
}

/// Soft-argmax depth and the four-hypothesis confidence (spec section 4) from the U-Net's
/// logits `[D, H, W]` and the hypotheses `[D, H, W]`.
fn depth_and_confidence(
    logits: &[f32],
    hyp: &[f32],
    d: usize,
    h: usize,
    w: usize,
) -> Result<(Array2<f32>, Array2<f32>)> {
    let hw = h * w;
    if logits.len() != d * hw || hyp.len() != d * hw || d == 0 {
        return Err(Error::Shape(format!(
            "depth from {} logits and {} hypotheses; [D={d}, H={h}, W={w}] needs {} each",
            logits.len(),
            hyp.len(),
            d * hw
        )));
    }
    let mut depth = vec![0f32; hw];
    let mut conf = vec![0f32; hw];
    const BLOCK: usize = 256;
    depth.par_chunks_mut(BLOCK).zip(conf.par_chunks_mut(BLOCK)).enumerate().for_each_init(
        || vec![0f32; (d + 4) * BLOCK],
        |scratch, (b, (dep, cf))| {
            with_avx512!(softmax_block(logits, hyp, d, hw, b * BLOCK, dep, cf, scratch))
        },
    );
    let depth = Array2::from_shape_vec((h, w), depth).map_err(|e| Error::Shape(e.to_string()))?;
    let conf = Array2::from_shape_vec((h, w), conf).map_err(|e| Error::Shape(e.to_string()))?;
    Ok((depth, conf))
}

/// [`depth_and_confidence`] of the pixels from `p0` on (`dep.len()` of them), each step a loop
/// over the block's pixels so that it vectorises; per pixel the sums run in hypothesis order.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn softmax_block(
    logits: &[f32],
    hyp: &[f32],
    d: usize,
    hw: usize,
    p0: usize,
    dep: &mut [f32],
    cf: &mut [f32],
    scratch: &mut [f32],
) {
    let n = dep.len();
    let (prob, rest) = scratch.split_at_mut(d * n);
    let (m, rest) = rest.split_at_mut(n);
    let (z, rest) = rest.split_at_mut(n);
    let (ks, _) = rest.split_at_mut(n);
    let row = |k: usize| &logits[k * hw + p0..k * hw + p0 + n];
    m.fill(f32::NEG_INFINITY);
    for k in 0..d {
        for (a, &l) in m.iter_mut().zip(row(k)) {
            *a = a.max(l);
        }
    }
    z.fill(0.0);
    for k in 0..d {
        let (pr, l) = (&mut prob[k * n..(k + 1) * n], row(k));
        for i in 0..n {
            pr[i] = crate::native::simd::exp(l[i] - m[i]);
            z[i] += pr[i];
        }
    }
    dep.fill(0.0);
    ks.fill(0.0);
    for k in 0..d {
        let (pr, hy) = (&mut prob[k * n..(k + 1) * n], &hyp[k * hw + p0..k * hw + p0 + n]);
        for i in 0..n {
            pr[i] /= z[i];
            dep[i] += pr[i] * hy[i];
            ks[i] += pr[i] * k as f32;
        }
    }
    for (i, c) in cf.iter_mut().enumerate() {
        let j = (ks[i].floor().max(0.0) as usize).min(d - 1);
        let (lo, hi) = (j.saturating_sub(1), (j + 2).min(d - 1));
        *c = (lo..=hi).map(|k| prob[k * n + i]).sum();
    }
}

fn to_array4(r: ort::Result<ArrayViewD<'_, f32>>, what: &str) -> Result<Array4<f32>> {
    let a = r.map_err(|e| Error::Runtime(format!("{what} output: {e}")))?;
    a.into_dimensionality::<ndarray::Ix4>()
        .map(|v| v.to_owned())
        .map_err(|e| Error::Model(format!("{what} output has an unexpected shape: {e}")))
}

fn to_array2(r: ort::Result<ArrayViewD<'_, f32>>, h: usize, w: usize, what: &str) -> Result<Array2<f32>> {
    let a = r.map_err(|e| Error::Runtime(format!("{what} output: {e}")))?;
    if a.len() != h * w {
        return Err(Error::Model(format!("{what} output has shape {:?}, expected [1, {h}, {w}]", a.shape())));
    }
    let v: Vec<f32> = a.iter().copied().collect();
    Array2::from_shape_vec((h, w), v).map_err(|e| Error::Model(format!("{what}: {e}")))
}

/// Shape of a view (for tests and callers that build problems by hand).
pub fn image_dims(img: ArrayView3<f32>) -> (usize, usize) {
    let (_, h, w) = img.dim();
    (h, w)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Spec section 4's depth and confidence, per pixel in f64.
    fn naive(logits: &[f32], hyp: &[f32], d: usize, hw: usize) -> (Vec<f32>, Vec<f32>) {
        (0..hw)
            .map(|p| {
                let l: Vec<f64> = (0..d).map(|k| f64::from(logits[k * hw + p])).collect();
                let m = l.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = l.iter().map(|v| (v - m).exp()).collect();
                let z: f64 = e.iter().sum();
                let pr: Vec<f64> = e.iter().map(|v| v / z).collect();
                let depth: f64 = (0..d).map(|k| pr[k] * f64::from(hyp[k * hw + p])).sum();
                let idx: f64 = (0..d).map(|k| pr[k] * k as f64).sum();
                let j = (idx.floor().max(0.0) as usize).min(d - 1);
                let conf: f64 = (j.saturating_sub(1)..=(j + 2).min(d - 1)).map(|k| pr[k]).sum();
                (depth as f32, conf as f32)
            })
            .unzip()
    }

    #[test]
    fn depth_and_confidence_match_the_definition() {
        // 300 pixels: one whole block of 256 and a partial one.
        for (d, h, w) in [(8, 15, 20), (3, 1, 7), (48, 2, 150)] {
            let hw = h * w;
            let logits: Vec<f32> = (0..d * hw).map(|i| ((i * 7919 % 1000) as f32 / 50.0) - 10.0).collect();
            let hyp: Vec<f32> =
                (0..d * hw).map(|i| 400.0 + (i / hw) as f32 * 2.5 + (i % 13) as f32).collect();
            let (dep, conf) = depth_and_confidence(&logits, &hyp, d, h, w).unwrap();
            let (want_d, want_c) = naive(&logits, &hyp, d, hw);
            for p in 0..hw {
                let (y, x) = (p / w, p % w);
                assert!(
                    (dep[[y, x]] - want_d[p]).abs() < 1e-3,
                    "D={d} pixel {p}: depth {} vs {}",
                    dep[[y, x]],
                    want_d[p]
                );
                assert!((conf[[y, x]] - want_c[p]).abs() < 1e-5, "D={d} pixel {p}: confidence");
            }
        }
        assert!(depth_and_confidence(&[0.0; 5], &[0.0; 6], 1, 1, 5).is_err());
    }
}
