//! [`OnnxBackend`]: the network's parts as the exported graphs, run by ONNX Runtime (any
//! execution provider runs this path). Each 3D U-Net's last transposed convolution and `prob`
//! layer are computed by [`crate::native::head`] (they have a portable path), from the weights
//! the `stageN_cost_rest` graph returns.

use std::sync::Mutex;

use ndarray::{Array2, ArrayD, ArrayView2, ArrayView3, ArrayView4, ArrayViewD, Axis};
use ort::session::{RunOptions, Session};
use ort::value::{DynValue, TensorRef};

use crate::engine::backend::{Backend, CostLayout, PlanStage, Slab, StageFeatures, Work};
use crate::engine::options::{BackendKind, EngineOptions, Tuning, WarpPath};
use crate::engine::problem::DepthProblem;
use crate::engine::warp::{pixel_major, PaddedPixels, WarpMatrix};
use crate::engine::{StageOutput, Timings};
use crate::error::{Error, Result};
use crate::geometry::epipole::EpipolePair;
use crate::io::images::{downsample_nearest2, nearest_half};
use crate::io::models::ModelSet;
use crate::native::head;
use crate::native::isa::Isa;
use crate::onnx::graph_path::{stage_volume, FeatureSessions, GraphStages};
use crate::onnx::runtime::{environment, lock, open_session, ort_err, SessionOptions};

/// Sessions over the graphs the engine calls (see [`crate::io::models::REQUIRED_GRAPHS`]).
pub struct OnnxBackend {
    feature_stem: Mutex<Session>,
    feature_tail: Mutex<Session>,
    /// The stages' graphs of the host path (warping and cost volumes on the host); not opened
    /// for the device path.
    host: Option<HostStages>,
    /// The stages' graphs of the device path, when [`EngineOptions::graph_warp`].
    graph: Option<GraphStages>,
    refine_res: Mutex<Session>,
    /// Run options: plain, and with the shared arena's shrinkage (see [`OnnxBackend::run_options`]).
    run_options: [RunOptions; 2],
    /// See [`Tuning::feature_pixels`].
    feature_pixels: usize,
}

/// Each stage's visibility network, 3D U-Net first layer and the rest of its U-Net.
struct HostStages {
    vis: [Mutex<Session>; 3],
    conv0: [Mutex<Session>; 3],
    cost_rest: [Mutex<Session>; 3],
}

impl OnnxBackend {
    /// The device path's stage graphs (absent when the backend was opened for the host path).
    fn device_graphs(&self) -> Result<&GraphStages> {
        self.graph.as_ref().ok_or_else(|| {
            Error::Model("the ONNX backend was not opened for the device path (--warp graph)".into())
        })
    }

    /// One stage's `stageN_volume` graph on host arrays, as the device path runs it: the cost
    /// volume `[1, C, D, H, W]` of `ref_features` `[P, C, H, W]`, `ref_curvature` `[P, 1, H, W]`,
    /// `src_features` `[P, C, Hs, Ws]`, the homographies `warps` and the hypotheses `hyp`
    /// `[D, H, W]` (tests and tools compare it with the engine's Rust warping). The backend must
    /// have been opened for the device path.
    #[allow(clippy::too_many_arguments)]
    pub fn run_stage_volume(
        &self,
        stage: usize,
        ref_features: ArrayView4<'_, f32>,
        ref_curvature: ArrayView4<'_, f32>,
        src_features: ArrayView4<'_, f32>,
        warps: &[WarpMatrix],
        hyp: ArrayView3<'_, f32>,
    ) -> Result<ArrayD<f32>> {
        stage_volume(self.device_graphs()?, stage, ref_features, ref_curvature, src_features, warps, hyp)
    }

    /// Load ONNX Runtime and open every graph the backend calls.
    pub fn open(models: &ModelSet, options: &EngineOptions, tuning: &Tuning) -> Result<Self> {
        let env = environment(options.ort_library.as_deref(), options.threads)?;
        let so = SessionOptions { device: options.device, threads: options.threads, ..tuning.session };
        let open = |key: &str| -> Result<Mutex<Session>> {
            Ok(Mutex::new(open_session(env, &models.graph_path(key)?, so)?))
        };
        let plain = RunOptions::new().map_err(ort_err("run options"))?;
        let mut shrink = RunOptions::new().map_err(ort_err("run options"))?;
        if tuning.session.shared_arena {
            shrink.set("memory.enable_memory_arena_shrinkage", "cpu:0").map_err(ort_err("run options"))?;
        }
        let graph_warp = match options.warp {
            WarpPath::Auto if options.graph_warp() && !GraphStages::present(models) => {
                tracing::warn!(
                    "{}: no device graphs (exported before manifest version 5): the warping and cost \
                     volumes run on the host; re-export with `python -m cdsmvs.export` to keep them on {}",
                    models.dir.display(),
                    options.device
                );
                false
            }
            _ => options.graph_warp(),
        };
        let (host, graph) = if graph_warp {
            (None, Some(GraphStages::open(models, options.device, &open)?))
        } else {
            let host = HostStages {
                vis: [open("stage1_vis")?, open("stage2_vis")?, open("stage3_vis")?],
                conv0: [open("stage1_conv0")?, open("stage2_conv0")?, open("stage3_conv0")?],
                cost_rest: [open("stage1_cost_rest")?, open("stage2_cost_rest")?, open("stage3_cost_rest")?],
            };
            (Some(host), None)
        };
        Ok(Self {
            feature_stem: open("feature_stem")?,
            feature_tail: open("feature_tail")?,
            host,
            graph,
            refine_res: open("refine_res")?,
            run_options: [plain, shrink],
            feature_pixels: tuning.feature_pixels,
        })
    }

    /// Options for a graph call; `last` marks the last call of a run of calls of one graph (the
    /// feature tails of a view, the slabs of a stage, the bands of the refinement): after it the
    /// shared arena returns its free regions to the system, so buffers sized for one graph do not
    /// linger while the next graph, of other sizes, allocates its own (repeated calls of one graph
    /// still reuse theirs without faulting pages in again).
    fn run_options(&self, last: bool) -> &RunOptions {
        &self.run_options[usize::from(last)]
    }

    /// The host path's stage graphs (absent when the backend was opened for the device path).
    fn host(&self) -> Result<&HostStages> {
        self.host.as_ref().ok_or_else(|| {
            Error::Model("the ONNX backend was opened for the device path (--warp graph); its host-path graphs are not loaded".into())
        })
    }

    /// `feature_stem` on `images` `[N, 3, h, w]`: the first layer's three branch maps.
    fn run_stem(&self, images: ArrayView4<f32>) -> Result<Vec<DynValue>> {
        let mut sess = lock(&self.feature_stem);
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
        branches: &[DynValue],
        epipoles: ArrayView2<f32>,
        last: bool,
        mut take: impl FnMut(usize, ArrayView4<f32>, ArrayView4<f32>) -> Result<()>,
    ) -> Result<()> {
        let n = epipoles.nrows();
        let mut sess = lock(&self.feature_tail);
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
            take(s, f, c)?;
        }
        Ok(())
    }
}

impl Backend for OnnxBackend {
    fn kind(&self) -> BackendKind {
        BackendKind::Onnx
    }

    /// The reference's first-layer branches are computed once (`feature_stem`) and shared by
    /// all its pairs; `feature_tail` then runs on at most [`Tuning::feature_pixels`] per call.
    fn features(
        &self,
        problem: &DepthProblem,
        epis: &[EpipolePair],
        work: Work<'_>,
    ) -> Result<Vec<StageFeatures>> {
        let npairs = problem.images.len() - 1;
        let ref_half = downsample_nearest2(&problem.images[0])?;
        let (_, h, w) = ref_half.dim();
        let chunk = match self.feature_pixels {
            0 => npairs,
            px => (px / (h * w).max(1)).clamp(1, npairs),
        };
        let mut stages: Vec<StageFeatures> = (0..3).map(|_| StageFeatures::default()).collect();

        let ref_branches = self.run_stem(ref_half.view().insert_axis(Axis(0)))?;
        drop(ref_half);

        for first in (0..npairs).step_by(chunk) {
            let n = chunk.min(npairs - first);
            let ep = Array2::from_shape_fn((n, 3), |(j, k)| epis[first + j].reference.to_f32()[k]);
            self.run_tail(&ref_branches, ep.view(), false, |s, f, c| {
                let st = &mut stages[s];
                st.size = (f.dim().2, f.dim().3);
                crate::limits::try_reserve(&mut st.curvature, c.len(), || {
                    format!("the stage {} curvatures of {n} pair(s) at {}x{}", s + 1, f.dim().3, f.dim().2)
                })?;
                for j in 0..n {
                    st.refs.push(pixel_major(f.index_axis(Axis(0), j)));
                    st.curvature.extend(c.index_axis(Axis(0), j).iter().copied());
                }
                Ok(())
            })?;
        }
        drop(ref_branches);
        for first in (0..npairs).step_by(chunk) {
            let n = chunk.min(npairs - first);
            let mut srcs = crate::limits::try_array(ndarray::Ix4(n, 3, h, w), 0.0f32, || {
                format!("the feature input of {n} source image(s) at {w}x{h}")
            })?;
            for j in 0..n {
                srcs.index_axis_mut(Axis(0), j).assign(&nearest_half(&problem.images[first + j + 1]));
            }
            let branches = self.run_stem(srcs.view())?;
            drop(srcs);
            let ep = Array2::from_shape_fn((n, 3), |(j, k)| epis[first + j].source.to_f32()[k]);
            self.run_tail(&branches, ep.view(), work.lean && first + n == npairs, |s, f, _| {
                for j in 0..n {
                    stages[s].srcs.push(PaddedPixels::from_chw(f.index_axis(Axis(0), j)));
                }
                Ok(())
            })?;
        }
        Ok(stages)
    }

    /// All pairs in one call, or one pair per call when running lean (the visibility network's
    /// 16-channel maps at the stage's resolution are sizeable).
    fn visibility(
        &self,
        stage: usize,
        entropy: &[f32],
        curvature: &[f32],
        npairs: usize,
        (hs, ws): (usize, usize),
        work: Work<'_>,
    ) -> Result<Vec<f32>> {
        let hw = hs * ws;
        let per_call = if work.lean { 1 } else { npairs };
        let mut vis: Vec<f32> = crate::limits::try_with_capacity(npairs * hw, || {
            format!("the stage {} visibility of {npairs} pair(s) at {ws}x{hs}", stage + 1)
        })?;
        for first in (0..npairs).step_by(per_call) {
            let n = per_call.min(npairs - first);
            let mut sess = lock(&self.host()?.vis[stage]);
            let outputs = sess
                .run_with_options(
                    ort::inputs![
                        "entropy" => TensorRef::from_array_view(
                            ([n, 1, hs, ws], &entropy[first * hw..(first + n) * hw]),
                        )
                        .map_err(ort_err("visibility input"))?,
                        "ref_curvature" => TensorRef::from_array_view(
                            ([n, 1, hs, ws], &curvature[first * hw..(first + n) * hw]),
                        )
                        .map_err(ort_err("visibility input"))?,
                    ],
                    self.run_options(work.lean && first + n == npairs),
                )
                .map_err(ort_err("visibility graph"))?;
            let (_, v) = outputs["vis"].try_extract_tensor::<f32>().map_err(ort_err("visibility output"))?;
            if v.len() != n * hw {
                return Err(Error::Model(format!(
                    "stage {} visibility graph returned {} values",
                    stage + 1,
                    v.len()
                )));
            }
            vis.extend_from_slice(v);
        }
        Ok(vis)
    }

    fn cost_layout(&self) -> CostLayout {
        CostLayout::Planar
    }

    fn conv0(
        &self,
        stage: usize,
        cost: &[f32],
        slab: Slab,
        skip: &mut [f32],
        _: Work<'_>,
        last: bool,
    ) -> Result<()> {
        let Slab { channels: c, height: hs, width: ws, d, k0, k1 } = slab;
        let (n, hw) = (slab.slices(), hs * ws);
        let mut sess = lock(&self.host()?.conv0[stage]);
        let outputs = sess
            .run_with_options(
                ort::inputs![
                    "cost" => TensorRef::from_array_view(([1usize, c, n, hs, ws], cost))
                        .map_err(ort_err("regularisation input"))?,
                ],
                self.run_options(last),
            )
            .map_err(ort_err("regularisation graph"))?;
        let (_, out) =
            outputs["skip"].try_extract_tensor::<f32>().map_err(ort_err("regularisation output"))?;
        let m = k1 - k0;
        if out.len() != 8 * m * hw {
            return Err(Error::Model(format!("stage {} conv0 returned {} values", stage + 1, out.len())));
        }
        for (co, o) in out.chunks(m * hw).enumerate() {
            skip[(co * d + k0) * hw..(co * d + k1) * hw].copy_from_slice(o);
        }
        Ok(())
    }

    fn logits(
        &self,
        stage: usize,
        skip: &[f32],
        (d, hs, ws): (usize, usize, usize),
        chunk: usize,
        work: Work<'_>,
    ) -> Result<Vec<f32>> {
        let mut sess = lock(&self.host()?.cost_rest[stage]);
        let outputs = sess
            .run_with_options(
                ort::inputs![
                    "skip" => TensorRef::from_array_view(([1usize, 8, d, hs, ws], skip))
                        .map_err(ort_err("regularisation input"))?,
                ],
                self.run_options(work.lean),
            )
            .map_err(ort_err("regularisation graph"))?;
        let tensor = |name: &str| {
            outputs[name]
                .try_extract_tensor::<f32>()
                .map(|(_, v)| v)
                .map_err(ort_err("regularisation output"))
        };
        let weights = head::HeadWeights::from_flat(tensor("head")?)?;
        head::logits(Isa::best(), skip, tensor("coarse")?, d, hs, ws, &weights, chunk, work.pool)
    }

    fn has_graph_cascade(&self) -> bool {
        self.graph.is_some()
    }

    fn graph_cascade(
        &self,
        problem: &DepthProblem,
        epipoles: &[EpipolePair],
        plan: &mut PlanStage<'_>,
        timings: &mut Timings,
    ) -> Result<Vec<StageOutput>> {
        let features = FeatureSessions { stem: &self.feature_stem, tail: &self.feature_tail };
        crate::onnx::graph_path::cascade(&features, self.device_graphs()?, problem, epipoles, plan, timings)
    }

    fn refine_residual(
        &self,
        image: &[f32],
        depth: &[f32],
        (rows, ww): (usize, usize),
        range: [f32; 3],
        _: Work<'_>,
        last: bool,
    ) -> Result<Vec<f32>> {
        let mut sess = lock(&self.refine_res);
        let outputs = sess
            .run_with_options(
                ort::inputs![
                    "image" => TensorRef::from_array_view(([1usize, 3, rows, ww], image))
                        .map_err(ort_err("refine input"))?,
                    "depth" => TensorRef::from_array_view(([1usize, rows / 2, ww / 2], depth))
                        .map_err(ort_err("refine input"))?,
                    "depth_range" => TensorRef::from_array_view(([1usize, 3], &range[..]))
                        .map_err(ort_err("refine input"))?,
                ],
                self.run_options(last),
            )
            .map_err(ort_err("refine graph"))?;
        let res = outputs["res"].try_extract_array::<f32>().map_err(ort_err("refine residual output"))?;
        if res.len() != rows * ww {
            return Err(Error::Model(format!(
                "refine residual output has shape {:?}, expected [1, {rows}, {ww}]",
                res.shape()
            )));
        }
        let mut out = crate::limits::try_with_capacity(rows * ww, || {
            format!("the refined depth's residual at {ww}x{rows}")
        })?;
        out.extend(res.iter().copied());
        Ok(out)
    }
}

fn view4<'a>(r: ort::Result<ArrayViewD<'a, f32>>, what: &str) -> Result<ArrayView4<'a, f32>> {
    let a = r.map_err(|e| Error::Runtime(format!("{what} output: {e}")))?;
    a.into_dimensionality::<ndarray::Ix4>()
        .map_err(|e| Error::Model(format!("{what} output has an unexpected shape: {e}")))
}
