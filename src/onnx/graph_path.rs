//! The device path (`--warp graph`): the cascade on the execution provider's device.
//!
//! The feature network's outputs, and each stage's cost volume, are bound to the device's memory
//! (ONNX Runtime I/O binding) and handed from graph to graph there; the host sends the images,
//! epipoles, homographies `[P, 3, 4]` and hypotheses `[D, H, W]`, and gets back each stage's
//! depth and confidence. Per stage, `stageN_volume` warps the sources (grid sampling) and builds
//! the visibility-weighted cost volume, `stageN_regularise` runs the 3D U-Net and the soft-argmax.

use std::sync::Mutex;
use std::time::Instant;

use ndarray::{Array2, Array3, Array4, ArrayD, ArrayView3, ArrayView4, Axis};
use ort::memory::{AllocationDevice, AllocatorType, MemoryInfo, MemoryType};
use ort::session::Session;
use ort::value::{DynValue, Tensor, ValueType};

use crate::engine::backend::PlanStage;
use crate::engine::problem::DepthProblem;
use crate::engine::warp::WarpMatrix;
use crate::engine::{StageOutput, Timings};
use crate::error::{Error, Result};
use crate::geometry::epipole::EpipolePair;
use crate::io::images::{downsample_nearest2, nearest_half};
use crate::io::models::ModelSet;
use crate::onnx::device::Device;
use crate::onnx::runtime::{lock, ort_err};

/// The device path's graphs (optional in a model set: written since manifest version 5).
pub const DEVICE_GRAPHS: [&str; 6] = [
    "stage1_volume",
    "stage1_regularise",
    "stage2_volume",
    "stage2_regularise",
    "stage3_volume",
    "stage3_regularise",
];

/// Sessions over the device path's stage graphs and where their tensors stay.
pub(crate) struct GraphStages {
    volume: [Mutex<Session>; 3],
    regularise: [Mutex<Session>; 3],
    device: Device,
}

/// The command that writes a model set with the device graphs.
fn reexport_hint(models: &ModelSet) -> String {
    format!(
        "re-export the checkpoint with `python -m cdsmvs.export --checkpoint CHECKPOINT --out {}` \
         (manifest version 5 or later), or use --warp host",
        models.dir.display()
    )
}

impl GraphStages {
    /// Check and open the device graphs of `models`; `open` opens one graph on the device.
    pub(crate) fn open(
        models: &ModelSet,
        device: Device,
        open: &dyn Fn(&str) -> Result<Mutex<Session>>,
    ) -> Result<Self> {
        let missing: Vec<&str> = DEVICE_GRAPHS.iter().copied().filter(|k| !models.has_graph(k)).collect();
        if !missing.is_empty() {
            return Err(Error::Model(format!(
                "{}: the device path (--warp graph) needs the graphs {}, which this model set lacks \
                 (manifest version {}); {}",
                models.dir.display(),
                missing.join(", "),
                models.manifest.version,
                reexport_hint(models)
            )));
        }
        for key in DEVICE_GRAPHS {
            models.verify_graph(key)?;
        }
        let pair = |s: usize| -> Result<(Mutex<Session>, Mutex<Session>)> {
            Ok((open(&format!("stage{s}_volume"))?, open(&format!("stage{s}_regularise"))?))
        };
        let (v1, r1) = pair(1)?;
        let (v2, r2) = pair(2)?;
        let (v3, r3) = pair(3)?;
        Ok(Self { volume: [v1, v2, v3], regularise: [r1, r2, r3], device })
    }

    /// Whether `models` has every device graph.
    pub(crate) fn present(models: &ModelSet) -> bool {
        DEVICE_GRAPHS.iter().all(|k| models.has_graph(k))
    }

    /// The memory tensors stay in between graphs: the GPU's for CUDA and TensorRT, else the host's
    /// (the CPU providers, and Core ML, whose inputs and outputs are host memory).
    fn device_memory(&self) -> Result<MemoryInfo<'static>> {
        let m = match self.device {
            Device::Cuda(i) | Device::TensorRt(i) => MemoryInfo::new(
                AllocationDevice::CUDA,
                i32::try_from(i).unwrap_or(i32::MAX),
                AllocatorType::Device,
                MemoryType::Default,
            ),
            _ => host_memory_raw(),
        };
        m.map_err(ort_err("device memory info"))
    }
}

fn host_memory_raw() -> ort::Result<MemoryInfo<'static>> {
    MemoryInfo::new(AllocationDevice::CPU, 0, AllocatorType::Device, MemoryType::Default)
}

fn host_memory() -> Result<MemoryInfo<'static>> {
    host_memory_raw().map_err(ort_err("host memory info"))
}

/// Run `sess` through an I/O binding: `inputs` wherever they are (ONNX Runtime copies host
/// values to the session's device), each of `outputs` left in `memory`.
fn run_bound(
    sess: &Mutex<Session>,
    inputs: &[(&str, &DynValue)],
    outputs: &[&str],
    memory: &MemoryInfo<'_>,
    what: &str,
) -> Result<Vec<DynValue>> {
    let mut sess = lock(sess);
    let err = ort_err(what);
    let mut binding = sess.create_binding().map_err(&err)?;
    for (name, value) in inputs {
        binding.bind_input(*name, *value).map_err(&err)?;
    }
    for name in outputs {
        binding.bind_output_to_device(*name, memory).map_err(&err)?;
    }
    let mut out = sess.run_binding(&binding).map_err(&err)?;
    outputs
        .iter()
        .map(|name| out.remove(*name).ok_or_else(|| Error::Model(format!("{what}: no output {name:?}"))))
        .collect()
}

/// A host tensor for a graph input.
fn host_tensor<D: ndarray::Dimension + 'static>(a: ndarray::Array<f32, D>, what: &str) -> Result<DynValue> {
    Ok(Tensor::from_array(a).map_err(ort_err(what))?.into_dyn())
}

/// The shape of a tensor value.
fn shape_of(v: &DynValue) -> Vec<usize> {
    match v.dtype() {
        ValueType::Tensor { shape, .. } => shape.iter().map(|&d| usize::try_from(d).unwrap_or(0)).collect(),
        _ => Vec::new(),
    }
}

/// A host output `[1, H, W]` as an `H x W` map.
fn host_map(v: &DynValue, (h, w): (usize, usize), what: &str) -> Result<Array2<f32>> {
    let (_, data) = v.try_extract_tensor::<f32>().map_err(ort_err(what))?;
    if data.len() != h * w {
        return Err(Error::Model(format!("{what}: {} values, expected {h}x{w}", data.len())));
    }
    let mut copy = crate::limits::try_with_capacity(h * w, || format!("{what} at {w}x{h}"))?;
    copy.extend_from_slice(data);
    Array2::from_shape_vec((h, w), copy).map_err(|e| Error::Shape(e.to_string()))
}

/// The per-source homographies as the `warp [P, 3, 4]` input.
fn warp_tensor(warps: &[WarpMatrix]) -> Array3<f32> {
    Array3::from_shape_fn((warps.len(), 3, 4), |(i, r, c)| {
        let m = &warps[i];
        if c < 3 {
            m.rot[r][c]
        } else {
            m.trans[r]
        }
    })
}

/// Every feature of one side (references or sources) of a problem, in device memory: per stage
/// `featureN`, and `curvatureN` for the references.
struct DeviceFeatures {
    features: Vec<DynValue>,
    curvatures: Vec<DynValue>,
}

/// The feature network's two graphs (the stem, then the tail with the epipoles).
pub(crate) struct FeatureSessions<'a> {
    pub stem: &'a Mutex<Session>,
    pub tail: &'a Mutex<Session>,
}

/// The feature network on `images` `[N, 3, h, w]` (N = 1: the reference, shared by every pair) with
/// `epipoles` `[P, 3]`, outputs left on the device.
fn device_features(
    backend: &FeatureSessions<'_>,
    images: Array4<f32>,
    epipoles: Array2<f32>,
    curvatures: bool,
    memory: &MemoryInfo<'_>,
) -> Result<DeviceFeatures> {
    let image = host_tensor(images, "feature input")?;
    let branches = run_bound(
        backend.stem,
        &[("image", &image)],
        &["branch0", "branch1", "branch2"],
        memory,
        "feature stem graph",
    )?;
    drop(image);
    let epipole = host_tensor(epipoles, "feature input")?;
    let names: &[&str] = if curvatures {
        &["feature1", "feature2", "feature3", "curvature1", "curvature2", "curvature3"]
    } else {
        &["feature1", "feature2", "feature3"]
    };
    let mut out = run_bound(
        backend.tail,
        &[
            ("branch0", &branches[0]),
            ("branch1", &branches[1]),
            ("branch2", &branches[2]),
            ("epipole", &epipole),
        ],
        names,
        memory,
        "feature tail graph",
    )?;
    let curvatures = out.split_off(3);
    Ok(DeviceFeatures { features: out, curvatures })
}

/// [`crate::engine::Backend::graph_cascade`] of the ONNX backend.
pub(crate) fn cascade(
    backend: &FeatureSessions<'_>,
    g: &GraphStages,
    problem: &DepthProblem,
    epis: &[EpipolePair],
    plan: &mut PlanStage<'_>,
    timings: &mut Timings,
) -> Result<Vec<StageOutput>> {
    let (memory, host) = (g.device_memory()?, host_memory()?);
    let t = Instant::now();
    let npairs = problem.images.len() - 1;
    let ref_half = downsample_nearest2(&problem.images[0])?.insert_axis(Axis(0));
    let (_, _, h, w) = ref_half.dim();
    let ep =
        |f: &dyn Fn(&EpipolePair) -> [f32; 3]| Array2::from_shape_fn((npairs, 3), |(j, k)| f(&epis[j])[k]);
    let refs = device_features(backend, ref_half, ep(&|e| e.reference.to_f32()), true, &memory)?;
    let mut srcs = crate::limits::try_array(ndarray::Ix4(npairs, 3, h, w), 0.0f32, || {
        format!("the feature input of {npairs} source image(s) at {w}x{h}")
    })?;
    for j in 0..npairs {
        srcs.index_axis_mut(Axis(0), j).assign(&nearest_half(&problem.images[j + 1]));
    }
    let sources = device_features(backend, srcs, ep(&|e| e.source.to_f32()), false, &memory)?;
    timings.features += t.elapsed().as_secs_f64();

    let mut stages: Vec<StageOutput> = Vec::with_capacity(3);
    for s in 0..3 {
        let t = Instant::now();
        let shape = shape_of(&refs.features[s]);
        let &[p, _, hs, ws] = shape.as_slice() else {
            return Err(Error::Model(format!("stage {} features have shape {shape:?}", s + 1)));
        };
        if p != npairs {
            return Err(Error::Model(format!("stage {} has features of {p} pairs, not {npairs}", s + 1)));
        }
        let prev = stages.last().map(|st| st.depth.view());
        let stage_plan = plan(s, prev, (hs, ws))?;
        if stage_plan.warps.len() != npairs {
            return Err(Error::Shape(format!("{} homographies for {npairs} pairs", stage_plan.warps.len())));
        }
        let warp = host_tensor(warp_tensor(&stage_plan.warps), "stage input")?;
        let hyp = host_tensor(stage_plan.hypotheses, "stage input")?;
        let cost = run_bound(
            &g.volume[s],
            &[
                ("ref_feature", &refs.features[s]),
                ("ref_curvature", &refs.curvatures[s]),
                ("src_feature", &sources.features[s]),
                ("warp", &warp),
                ("hypotheses", &hyp),
            ],
            &["cost"],
            &memory,
            "stage volume graph",
        )?;
        timings.warp += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let out = run_bound(
            &g.regularise[s],
            &[("cost", &cost[0]), ("hypotheses", &hyp)],
            &["depth", "confidence"],
            &host,
            "stage regularisation graph",
        )?;
        drop(cost);
        let depth = host_map(&out[0], (hs, ws), "stage depth output")?;
        let confidence = host_map(&out[1], (hs, ws), "stage confidence output")?;
        timings.regularisation += t.elapsed().as_secs_f64();
        stages.push(StageOutput { depth, confidence });
    }
    Ok(stages)
}

/// One stage's `stageN_volume` graph on host arrays, as the device path runs it: the cost volume
/// `[1, C, D, H, W]` of `ref_features` `[P, C, H, W]`, `ref_curvature` `[P, 1, H, W]`,
/// `src_features` `[P, C, Hs, Ws]`, the homographies `warps` and the hypotheses `hyp`
/// `[D, H, W]` (see [`crate::onnx::OnnxBackend::run_stage_volume`]).
pub(crate) fn stage_volume(
    g: &GraphStages,
    stage: usize,
    ref_features: ArrayView4<'_, f32>,
    ref_curvature: ArrayView4<'_, f32>,
    src_features: ArrayView4<'_, f32>,
    warps: &[WarpMatrix],
    hyp: ArrayView3<'_, f32>,
) -> Result<ArrayD<f32>> {
    let sess = g.volume.get(stage).ok_or_else(|| Error::Model(format!("no stage {}", stage + 1)))?;
    let what = |input: &str| format!("the stage {} volume's {input} input", stage + 1);
    let inputs = [
        host_tensor(crate::limits::try_copy(ref_features, || what("reference features"))?, "stage input")?,
        host_tensor(crate::limits::try_copy(ref_curvature, || what("curvature"))?, "stage input")?,
        host_tensor(crate::limits::try_copy(src_features, || what("source features"))?, "stage input")?,
        host_tensor(warp_tensor(warps), "stage input")?,
        host_tensor(crate::limits::try_copy(hyp, || what("hypotheses"))?, "stage input")?,
    ];
    let names = ["ref_feature", "ref_curvature", "src_feature", "warp", "hypotheses"];
    let bound: Vec<(&str, &DynValue)> = names.iter().copied().zip(inputs.iter()).collect();
    let out = run_bound(sess, &bound, &["cost"], &host_memory()?, "stage volume graph")?;
    let cost = out[0].try_extract_array::<f32>().map_err(ort_err("stage volume output"))?;
    crate::limits::try_copy(cost, || format!("the stage {} cost volume copied out", stage + 1))
}
