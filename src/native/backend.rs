//! [`NativeBackend`]: the network's parts on the engine's own kernels (AVX-512, AVX2 + FMA or
//! portable code, as `EngineOptions::cpu_level` asks and the CPU has), with the weights
//! the export writes into `kernel_weights` (a graph without inputs, read once through ONNX
//! Runtime).

use rayon::prelude::*;

use crate::engine::backend::{Backend, CostLayout, Slab, StageFeatures, Work};
use crate::engine::options::{BackendKind, EngineOptions, Tuning};
use crate::engine::problem::DepthProblem;
use crate::engine::warp::{pixel_major_rows, pixel_major_rows_in, PaddedPixels};
use crate::error::{Error, Result};
use crate::geometry::epipole::EpipolePair;
use crate::io::images::nearest_half;
use crate::io::models::ModelSet;
use crate::native::conv::{ConvWeights, SlabLayout};
use crate::native::cost_body::Body;
use crate::native::cost_conv0::{conv0_slab, conv0_weights};
use crate::native::feature_net::{FeatureNet, Features};
use crate::native::head;
use crate::native::refine::RefineNet;
use crate::native::visibility::VisNet;
use crate::native::{ConvAlgorithm, Isa};
use crate::onnx::runtime::{environment, graph_constants, SessionOptions};

// The layers `Precision::Bf16` runs in bf16: those that met the accuracy goal (DTU depth
// against fp32 within p99 0.05 and p99.9 0.2 depth intervals) together. Each other layer of the
// feature network or the 3D U-Nets alone moved depth by more (its curvature attention, a softmax
// at temperature 0.01, and the cost softmax amplify bf16's rounding); docs/precision.md has
// every layer's measurement. Softmax, soft-argmax, confidence, the visibility network, the
// refinement and fusion are fp32 always.
/// Feature network layers in bf16 (their curvature channels stay fp32, see `FeatureNet::use_bf16`).
const BF16_FEATURE_LAYERS: &[&str] = &["inner2", "out3"];
/// 3D U-Net layers (`convK` of each stage) in bf16.
const BF16_BODY_LAYERS: &[usize] = &[];
/// Whether each U-Net's `conv0` (on the cost volume) runs in bf16.
const BF16_CONV0: bool = false;

// The convolutions `ConvAlgorithm::Fast` runs as Winograd F(m, r) down the kernel's columns:
// those that met the accuracy goal (DTU depth against direct within p99 0.01 and p99.9 0.03
// depth intervals) and ran faster than the direct tiles, by measurement (docs/performance.md has
// every layer's numbers, docs/precision.md the accuracy).
// The 3x3 branches on 3 to 19 channels, `conv2` and `conv0` stay direct: their fast forms
// ran slower (the transforms cost more than the 2x fewer multiply-adds save on so few channels).
/// Feature network branches as `(layer, kernel size, m)`.
const FAST_FEATURE_BRANCHES: &[(&str, usize, usize)] = &[
    ("conv00", 7, 6),
    ("conv00", 11, 4),
    ("conv01", 5, 4),
    ("conv01", 7, 6),
    ("conv10", 5, 6),
    ("conv11", 5, 6),
    ("conv20", 3, 6),
    ("conv21", 3, 6),
    ("out1", 3, 6),
];
/// 3D U-Net layers `(k, m)` of every stage (`conv2`, `conv4`, `conv6`).
const FAST_BODY_LAYERS: &[(usize, usize)] = &[(4, 4), (6, 4)];
/// `m` of each U-Net's `conv0` (0: direct).
const FAST_CONV0: usize = 0;
// The 3x3x3 convolutions `ConvAlgorithm::Fast` runs as 3D Winograd F(2x2x2, 3x3x3), before
// any 1D form above: none yet. Measured layer by layer at three stages (`same_speed`,
// `winograd3d_speed`; see docs/performance.md), its input transform (the 64 transformed values
// per tile and channel, 8x the source, through memory) kept it slower than the current choice
// at AVX-512 in every layer but conv6 at stage 1 (within the noise, and slower there at AVX2);
// an AVX2-only list (conv2 gains there) would end the engine's bit-equal AVX2 and AVX-512 maps.
/// 3D U-Net layers `k` of every stage (`conv2`, `conv4`, `conv6`).
const WINOGRAD3D_BODY_LAYERS: &[usize] = &[];
/// Whether each U-Net's `conv0` runs as 3D Winograd.
const WINOGRAD3D_CONV0: bool = false;

/// The weights of every native kernel.
pub struct NativeBackend {
    features: FeatureNet,
    conv0: [ConvWeights; 3],
    vis: [VisNet; 3],
    body: [Body; 3],
    refine: RefineNet,
    /// The instruction set every kernel of this backend runs with (per engine, not per process).
    isa: Isa,
}

impl NativeBackend {
    /// Whether this CPU has vector code of the native kernels (AVX-512, or AVX2 with FMA): where
    /// `BackendKind::Auto` picks them.
    pub fn available() -> bool {
        Isa::best().is_vector()
    }

    /// The instruction set the kernels run with.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Read the weights from `models`' `kernel_weights`; an error when the CPU lacks the
    /// instruction set `options.cpu_level` asks for, or the export lacks a kernel's weights
    /// (says to re-export or use the ONNX backend). On a CPU with neither AVX-512 nor AVX2 the
    /// kernels run only when asked for by `cpu_level = portable` (they are slow).
    pub fn open(models: &ModelSet, options: &EngineOptions, tuning: &Tuning) -> Result<Self> {
        let isa = options.cpu_level.isa()?;
        if !isa.is_vector() && options.cpu_level != crate::native::CpuLevel::Portable {
            return Err(Error::InvalidOption {
                name: "backend",
                value: "native".into(),
                msg: "this CPU has neither AVX-512 nor AVX2 with FMA, which the native kernels need; \
                      use --backend onnx (or auto), or --cpu-level portable for the slow portable kernels"
                    .into(),
            });
        }
        let env = environment(options.ort_library.as_deref(), options.threads)?;
        let path = models.graph_path("kernel_weights")?;
        let so = SessionOptions { threads: options.threads, ..tuning.session };
        let map = graph_constants(env, &path, so)?;
        let fix = |e: Error| {
            Error::Model(format!(
                "{e}; re-export the models (`python -m cdsmvs.export`) or use --backend onnx"
            ))
        };
        let bf16 = options.precision.bf16_for(isa)?;
        let mut features = FeatureNet::from_tensors(&map).map_err(fix)?;
        let mut conv0 = [conv0_weights(&map, 1)?, conv0_weights(&map, 2)?, conv0_weights(&map, 3)?];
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
        let mut body = [
            Body::load(&map, 1).map_err(fix)?,
            Body::load(&map, 2).map_err(fix)?,
            Body::load(&map, 3).map_err(fix)?,
        ];
        if let Some(cpu) = bf16 {
            features.use_bf16(cpu, BF16_FEATURE_LAYERS);
            if BF16_CONV0 {
                conv0.iter_mut().for_each(|w| w.use_bf16(cpu, 0));
            }
            body.iter_mut().for_each(|b| b.use_bf16(cpu, BF16_BODY_LAYERS));
        }
        if options.conv == ConvAlgorithm::Fast {
            features.use_fast(FAST_FEATURE_BRANCHES).map_err(fix)?;
            body.iter_mut().try_for_each(|b| b.use_fast(FAST_BODY_LAYERS))?;
            conv0.iter_mut().try_for_each(|w| w.use_fast(FAST_CONV0))?;
            body.iter_mut().try_for_each(|b| b.use_winograd3d(WINOGRAD3D_BODY_LAYERS))?;
            conv0.iter_mut().try_for_each(|w| w.use_winograd3d(WINOGRAD3D_CONV0))?;
        }
        tracing::debug!("native kernels: {isa}, {}, {} convolutions", options.precision, options.conv);
        Ok(Self { features, conv0, vis, body, refine: RefineNet::load(&map)?, isa })
    }
}

impl Backend for NativeBackend {
    fn kind(&self) -> BackendKind {
        BackendKind::Native
    }

    fn features(
        &self,
        problem: &DepthProblem,
        epis: &[EpipolePair],
        work: Work<'_>,
    ) -> Result<Vec<StageFeatures>> {
        let net = &self.features;
        let npairs = problem.images.len() - 1;
        let mut stages: Vec<StageFeatures> = (0..3).map(|_| StageFeatures::default()).collect();
        let Work { pool, lean } = work;
        // Unless running lean, the pairs' tails run side by side: their small layers leave a
        // core idle at each join, which the other pair's work fills.
        let each = |f: &(dyn Fn(usize) -> Result<Features> + Sync)| -> Result<Vec<Features>> {
            if lean {
                (0..npairs).map(f).collect()
            } else {
                (0..npairs).into_par_iter().map(f).collect()
            }
        };
        // The pixel-major copies outlive this step: from the pool (back after their stage)
        // unless lean, where a pool buffer would often be a larger one (+50 MB at 1536x1152).
        let isa = self.isa;
        let stem = net.stem(nearest_half(&problem.images[0]), isa, pool)?;
        let refs = each(&|i| net.tail(&stem, epis[i].reference.to_f32(), true, isa, pool));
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
            let stem = net.stem(nearest_half(&problem.images[i + 1]), isa, pool)?;
            let f = net.tail(&stem, epis[i].source.to_f32(), false, isa, pool);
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
        Ok(stages)
    }

    fn visibility(
        &self,
        stage: usize,
        entropy: &[f32],
        curvature: &[f32],
        pairs: usize,
        (hs, ws): (usize, usize),
        work: Work<'_>,
    ) -> Result<Vec<f32>> {
        let hw = hs * ws;
        let mut vis: Vec<f32> = Vec::with_capacity(pairs * hw);
        for i in 0..pairs {
            let (e, c) = (&entropy[i * hw..(i + 1) * hw], &curvature[i * hw..(i + 1) * hw]);
            vis.extend(self.vis[stage].run(e, c, hs, ws, self.isa, work.pool)?);
        }
        Ok(vis)
    }

    fn cost_layout(&self) -> CostLayout {
        CostLayout::Padded
    }

    fn conv0(
        &self,
        stage: usize,
        cost: &[f32],
        slab: Slab,
        skip: &mut [f32],
        _: Work<'_>,
        _: bool,
    ) -> Result<()> {
        let layout = SlabLayout::new(slab.channels, slab.slices(), slab.height, slab.width);
        conv0_slab(&self.conv0[stage], cost, layout, skip, slab.d, slab.k0, self.isa)
    }

    fn logits(
        &self,
        stage: usize,
        skip: &[f32],
        (d, hs, ws): (usize, usize, usize),
        chunk: usize,
        work: Work<'_>,
    ) -> Result<Vec<f32>> {
        let body = &self.body[stage];
        let coarse = body.coarse(skip, (d, hs, ws), self.isa, work.pool)?;
        let l = head::logits(self.isa, skip, &coarse, d, hs, ws, &body.head, chunk, work.pool)?;
        work.pool.put(coarse);
        Ok(l)
    }

    fn refine_residual(
        &self,
        image: &[f32],
        depth: &[f32],
        size: (usize, usize),
        range: [f32; 3],
        work: Work<'_>,
        _: bool,
    ) -> Result<Vec<f32>> {
        self.refine.residual(image, depth, size, range, self.isa, work.pool)
    }
}
