//! The seam between the orchestration ([`crate::engine`]) and the network's parts: a
//! [`Backend`] computes the feature network, the visibility networks, each stage's 3D U-Net and
//! the refinement residual; the engine does everything between them (epipoles, the cascade,
//! warping and cost accumulation, depth and confidence, the upsampling of the refinement).
//!
//! Two backends implement it: [`crate::native::NativeBackend`] (the engine's own AVX-512
//! kernels) and [`crate::onnx::OnnxBackend`] (the exported graphs through ONNX Runtime).

use ndarray::{Array3, ArrayView2};

use crate::engine::buffers::{AlignedVec, Pool};
use crate::engine::estimate::{StageOutput, Timings};
use crate::engine::options::BackendKind;
use crate::engine::problem::DepthProblem;
use crate::engine::warp::{PaddedPixels, WarpMatrix};
use crate::error::{Error, Result};
use crate::geometry::epipole::EpipolePair;

/// One stage's features of a problem, in the layouts the warping kernels read.
#[derive(Default)]
pub struct StageFeatures {
    /// `(height, width)` of the stage's maps.
    pub size: (usize, usize),
    /// Per pair, the reference's features `[H * W][C]` (the epipole-dependent weighting makes
    /// them differ from pair to pair).
    pub refs: Vec<AlignedVec>,
    /// Per pair, the source's padded pixel-major features.
    pub srcs: Vec<PaddedPixels>,
    /// `|NC|` of the reference copies, `[P][H * W]`.
    pub curvature: Vec<f32>,
}

/// How a backend wants the slabs of a cost volume laid out (the engine accumulates them).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CostLayout {
    /// [`crate::native::conv::SlabLayout`]: zero-bordered planes, slice-major.
    Padded,
    /// Dense `[C][N][H * W]`, as the `stageN_conv0` graphs take it.
    Planar,
}

/// A slab of a stage's cost volume: slices `k0 - 1 ..= k1` of `d` hypotheses (zeros outside
/// `0..d`) of `channels` maps of `height x width`.
#[derive(Debug, Clone, Copy)]
pub struct Slab {
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    pub d: usize,
    pub k0: usize,
    pub k1: usize,
}

impl Slab {
    /// Slices the slab holds (`k1 - k0` hypotheses and one of context on either side).
    pub fn slices(&self) -> usize {
        self.k1 - self.k0 + 2
    }
}

/// Where a backend works: the engine's reusable buffers and whether the problem runs lean.
#[derive(Clone, Copy)]
pub struct Work<'a> {
    /// Buffers kept from one estimate to the next (cleared after each stage when lean).
    pub pool: &'a Pool,
    /// Trade time for memory (see [`crate::engine::EngineOptions::lean_memory`]).
    pub lean: bool,
}

/// What the engine computes for one stage of the device path ([`Backend::graph_cascade`]): the
/// hypotheses `[D, H, W]` and, per source, the homography from the reference's pixels to the
/// source's (the rest of the stage runs as graphs on the device).
pub struct StagePlan {
    pub hypotheses: Array3<f32>,
    pub warps: Vec<WarpMatrix>,
}

/// The engine's part of each stage of the device path: called with the stage (0, 1, 2), the
/// previous stage's depth (none for the first) and the stage's feature size `(H, W)`.
pub type PlanStage<'a> =
    dyn FnMut(usize, Option<ArrayView2<'_, f32>>, (usize, usize)) -> Result<StagePlan> + 'a;

/// The network's parts. Every method computes the spec's result for its inputs; the layouts are
/// the engine's (row-major maps, `[P][H * W]` for per-pair maps). `last` marks the last call of a
/// run of calls of one part in a lean problem, after which a backend may return memory.
pub trait Backend: Send + Sync {
    /// Which backend this is.
    fn kind(&self) -> BackendKind;

    /// The feature network on every pair of `problem` (half-resolution images, the pairs'
    /// epipoles): per stage, the references' and sources' features and the references' `|NC|`.
    fn features(
        &self,
        problem: &DepthProblem,
        epipoles: &[EpipolePair],
        work: Work<'_>,
    ) -> Result<Vec<StageFeatures>>;

    /// Stage `stage`'s visibility network on `pairs` pairs: entropy and curvature `[P][H * W]`
    /// in, visibility `[P][H * W]` out.
    fn visibility(
        &self,
        stage: usize,
        entropy: &[f32],
        curvature: &[f32],
        pairs: usize,
        size: (usize, usize),
        work: Work<'_>,
    ) -> Result<Vec<f32>>;

    /// The layout [`Backend::conv0`] reads its slabs in.
    fn cost_layout(&self) -> CostLayout;

    /// The first layer of stage `stage`'s 3D U-Net on one slab of the cost volume: writes its
    /// output for hypotheses `k0..k1` into `skip` (`[8][D][H * W]`).
    fn conv0(
        &self,
        stage: usize,
        cost: &[f32],
        slab: Slab,
        skip: &mut [f32],
        work: Work<'_>,
        last: bool,
    ) -> Result<()>;

    /// The rest of stage `stage`'s 3D U-Net on conv0's output `skip` (`[8][D][H * W]`, `dims`
    /// `(D, H, W)`): the probability logits `[D][H * W]`. `chunk` bounds the slices the head
    /// holds at once.
    fn logits(
        &self,
        stage: usize,
        skip: &[f32],
        dims: (usize, usize, usize),
        chunk: usize,
        work: Work<'_>,
    ) -> Result<Vec<f32>>;

    /// Whether [`Backend::graph_cascade`] runs (the ONNX backend opened for the device path).
    fn has_graph_cascade(&self) -> bool {
        false
    }

    /// The device path: the feature network and every stage (warping, cost volume, 3D U-Net,
    /// depth and confidence) as graphs on the backend's device, with `plan`'s hypotheses and
    /// homographies; returns each stage's depth and confidence (all that leaves the device).
    fn graph_cascade(
        &self,
        _problem: &DepthProblem,
        _epipoles: &[EpipolePair],
        _plan: &mut PlanStage<'_>,
        _timings: &mut Timings,
    ) -> Result<Vec<StageOutput>> {
        Err(Error::Model(format!(
            "the {} backend has no device path (--warp graph needs --backend onnx)",
            self.kind()
        )))
    }

    /// The refinement's residual on a band of `rows` image rows: `image` `[3][rows][W]`, `depth`
    /// the stage-3 depth of those rows `[rows / 2][W / 2]`, `range` `[min, max, interval]`;
    /// returns `[rows][W]`.
    fn refine_residual(
        &self,
        image: &[f32],
        depth: &[f32],
        size: (usize, usize),
        range: [f32; 3],
        work: Work<'_>,
        last: bool,
    ) -> Result<Vec<f32>>;
}
