//! The arguments every command shares (engine, fusion, threads and logging) and what they become:
//! engine options, the fusion method, the scene, the models.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use cdsmvs::engine::{BackendKind, EngineOptions, Resolution, WarpPath};
use cdsmvs::fusion::{parse_prob_thresholds, ConsistencyOptions, FusionMethod, GipumaOptions};
use cdsmvs::io::models::{default_models_search, ModelSet, ModelsSearch};
use cdsmvs::io::ply::PlyFormat;
use cdsmvs::onnx::runtime::{find_onnxruntime, OrtSearch};
use cdsmvs::onnx::Device;
use cdsmvs::pipeline::DepthMask;
use cdsmvs::scene::Scene;
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum Lean {
    Auto,
    On,
    Off,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum Fusion {
    /// Gipuma / fusibile: disparity-space check against every other view, used-pixel marking.
    Gipuma,
    /// MVSNet-style geometric consistency: reprojection and relative depth checks.
    Consistency,
}

/// Everything that changes an estimate (recorded in the depth store), and where the models are.
#[derive(Debug, Args)]
pub(crate) struct EngineArgs {
    /// Folder of exported ONNX graphs with manifest.json, or the name of a set fetched with
    /// `cdsmvs-run models get NAME` [default: the installed models, share/cdsmvs/models beside the
    /// command's bin/, else a checkout's models/; see docs/install.md].
    #[arg(long)]
    pub(crate) models: Option<PathBuf>,
    /// Views per depth map, the reference included.
    #[arg(long, default_value_t = 5)]
    pub(crate) views: usize,
    /// Number of base depth hypotheses spanning each view's depth range.
    #[arg(long, default_value_t = 192)]
    pub(crate) numdepth: u32,
    /// Hypotheses per cascade stage, coarse to fine (each a multiple of 8).
    #[arg(long, default_value = "48,32,8")]
    pub(crate) ndepths: String,
    /// Hypothesis spacing per stage in base intervals (stage 1 spans the whole range).
    #[arg(long, default_value = "4,1.5,0.75")]
    pub(crate) ratios: String,
    /// Factor on the cam files' depth interval (DTU's evaluation uses 1.06).
    #[arg(long, default_value_t = 1.0)]
    pub(crate) interval_scale: f64,
    /// Exact network input size WxH (multiples of 64); overrides --max-size.
    #[arg(long)]
    pub(crate) size: Option<String>,
    /// Scale images down so the long side is at most this, then to multiples of 64.
    #[arg(long, default_value_t = 1600)]
    pub(crate) max_size: u32,
    /// Keep the pixels: pad to multiples of 64 instead of resizing (still scaled down past --max-size).
    #[arg(long)]
    pub(crate) pad: bool,
    /// Softmax temperature of the dynamic convolutions (must match the exported graphs).
    #[arg(long, default_value_t = 0.01)]
    pub(crate) temperature: f64,
    /// Only these reference views (comma-separated view indices); default all.
    #[arg(long)]
    pub(crate) refs: Option<String>,
    /// Middlebury: grow the README's bounding box by this fraction of its size on each side; the
    /// grown box gives the depth ranges and the volume fused points are kept in.
    #[arg(long, default_value_t = 0.02)]
    pub(crate) bbox_margin: f64,
    /// Largest image accepted, in pixels (checked from the header before decoding; 0: no limit).
    #[arg(long, default_value_t = cdsmvs::io::images::DEFAULT_MAX_IMAGE_PIXELS)]
    pub(crate) max_image_pixels: u64,
    /// Folder of per-image masks (MASKS/NAME.png for images/NAME, or NAME with its extension
    /// replaced by .png; 0 = no depth there) [default: masks/ beside images/ when it exists].
    #[arg(long)]
    pub(crate) masks: Option<PathBuf>,
    /// The ONNX Runtime library to load [default: ORT_DYLIB_PATH, the onnxruntime wheel beside
    /// the command, the project's .venv, system paths; see docs/install.md].
    #[arg(long)]
    pub(crate) ort_library: Option<PathBuf>,
    /// How the network is computed: native (the engine's AVX-512 or AVX2 kernels), onnx (the
    /// exported graphs through ONNX Runtime) or auto (native where the CPU has AVX-512 or AVX2+FMA).
    #[arg(long, default_value = "auto")]
    pub(crate) backend: BackendKind,
    /// Instruction set of the native kernels: auto (the best the CPU has), avx512, avx2 or
    /// portable; one the CPU lacks is an error, and so is any but auto where ONNX Runtime runs.
    #[arg(long, default_value = "auto")]
    pub(crate) cpu_level: cdsmvs::native::CpuLevel,
    /// Precision of the native convolutions: fp32, or bf16 (bf16 weights and inputs, fp32
    /// accumulation, in the layers docs/precision.md lists; CPUs with AVX512_BF16, native backend).
    #[arg(long, default_value = "fp32")]
    pub(crate) precision: cdsmvs::native::Precision,
    /// How the native kernels compute convolutions: fast (Winograd, in the layers
    /// docs/performance.md lists, within 0.01 depth intervals p99 of direct) or direct.
    #[arg(long, default_value = "fast")]
    pub(crate) conv: cdsmvs::native::ConvAlgorithm,
    /// Where the network runs: `cpu`, `cuda[:N]`, `tensorrt[:N]`, `openvino` or `coreml`; a list of GPUs
    /// (cuda:0,1) deals the reference views over them, one engine each (one-shot runs; give each
    /// `estimate` shard its own device).
    #[arg(long, default_value = "cpu")]
    pub(crate) device: String,
    /// Where the warping and cost volumes are computed: graph (the device path: the stages as
    /// graphs on the device, nothing large crosses the bus; needs the onnx backend), host (the
    /// engine's Rust kernels) or auto (graph on cuda, tensorrt and coreml).
    #[arg(long, default_value = "auto")]
    pub(crate) warp: WarpPath,
    /// Trade time for peak memory: on, off, or auto (on above 1 MP network inputs).
    #[arg(long, value_enum, default_value_t = Lean::Auto)]
    pub(crate) lean_memory: Lean,
    /// Load views in turn instead of the next one while the current one is estimated.
    #[arg(long)]
    pub(crate) no_prefetch: bool,
}

/// Fusion settings (none of them changes the depth store).
#[derive(Debug, Args)]
pub(crate) struct FusionArgs {
    /// Fusion method.
    #[arg(long, value_enum, default_value_t = Fusion::Gipuma)]
    pub(crate) fusion: Fusion,
    /// Per-stage confidence a pixel needs to be fused (one value or three, comma-separated).
    #[arg(long, default_value = "0,0,0")]
    pub(crate) prob_thresholds: String,
    /// Drop depths within this many base intervals of either end of a view's depth range before
    /// fusion (a surface beyond the range is estimated at the clamp); 0: off.
    #[arg(long, default_value_t = 1.0)]
    pub(crate) range_end_mask: f64,
    /// Keep depths outside the scene's volume (Middlebury: the README box plus --bbox-margin).
    #[arg(long)]
    pub(crate) no_volume_crop: bool,
    /// Gipuma: largest disparity difference (pixels, f*baseline/depth) for two views to agree.
    #[arg(long, default_value_t = 0.1)]
    pub(crate) disp_thresh: f32,
    /// Gipuma: other views that must agree for a point to be kept.
    #[arg(long, default_value_t = 2)]
    pub(crate) num_consistent: usize,
    /// Gipuma: largest angle between normals (degrees) for two views to agree; off by default.
    #[arg(long)]
    pub(crate) normal_thresh: Option<f32>,
    /// Consistency: largest reprojection error in pixels.
    #[arg(long, default_value_t = 1.0)]
    pub(crate) reproj_px: f32,
    /// Consistency: largest relative depth difference.
    #[arg(long, default_value_t = 0.01)]
    pub(crate) rel_depth: f32,
    /// Consistency: source views that must agree.
    #[arg(long, default_value_t = 3)]
    pub(crate) min_views: usize,
    /// Write the PLY as ASCII instead of binary little-endian.
    #[arg(long)]
    pub(crate) ascii: bool,
}

#[derive(Debug, Args)]
pub(crate) struct CommonArgs {
    /// Threads for ONNX Runtime and the Rust side (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub(crate) threads: usize,
    /// More log output (-v info, -vv debug); RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count)]
    pub(crate) verbose: u8,
    /// No progress bar or summary.
    #[arg(short, long)]
    pub(crate) quiet: bool,
}

pub(crate) fn parse_list<T: std::str::FromStr, const N: usize>(name: &str, text: &str) -> Result<[T; N]> {
    let vals: Vec<T> = text
        .split(',')
        .map(|s| s.trim().parse::<T>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| anyhow::anyhow!("--{name} {text:?}: expected {N} comma-separated numbers"))?;
    vals.try_into().map_err(|_| anyhow::anyhow!("--{name} {text:?}: expected exactly {N} values"))
}

pub(crate) fn parse_size(text: &str) -> Result<(u32, u32)> {
    let (w, h) = text
        .to_ascii_lowercase()
        .split_once('x')
        .and_then(|(w, h)| Some((w.trim().parse::<u32>().ok()?, h.trim().parse::<u32>().ok()?)))
        .with_context(|| format!("--size {text:?}: expected WxH, e.g. 640x512"))?;
    Ok((w, h))
}

/// The engine options of `e` and the devices `--device` names (the options' `device` is the
/// first; each device's options are validated).
pub(crate) fn engine_options(e: &EngineArgs, threads: usize) -> Result<(EngineOptions, Vec<Device>)> {
    let resolution = match (&e.size, e.pad) {
        (Some(_), true) => {
            bail!("--size and --pad exclude each other: --size resizes, --pad keeps the pixels")
        }
        (Some(s), false) => {
            let (w, h) = parse_size(s)?;
            Resolution::Exact(w, h)
        }
        (None, true) => Resolution::Pad { max_size: Some(e.max_size) },
        (None, false) => Resolution::MaxSize(e.max_size),
    };
    let options = EngineOptions {
        views: e.views,
        numdepth: e.numdepth,
        ndepths: parse_list("ndepths", &e.ndepths)?,
        ratios: parse_list("ratios", &e.ratios)?,
        interval_scale: e.interval_scale,
        resolution,
        threads,
        temperature: e.temperature,
        ort_library: Some(onnxruntime_library(e)?),
        backend: e.backend,
        cpu_level: e.cpu_level,
        precision: e.precision,
        conv: e.conv,
        device: Device::Cpu,
        lean_memory: match e.lean_memory {
            Lean::Auto => None,
            Lean::On => Some(true),
            Lean::Off => Some(false),
        },
        warp: e.warp,
    };
    let devices = Device::parse_list(&e.device)?;
    for &device in &devices {
        EngineOptions { device, ..options.clone() }.validate()?;
    }
    if let Some(lib) = &options.ort_library {
        cdsmvs::onnx::library_check::check_onnxruntime_library(lib)?;
    }
    cdsmvs::io::images::set_max_image_pixels(e.max_image_pixels);
    let first = devices.first().copied().unwrap_or(Device::Cpu);
    Ok((EngineOptions { device: first, ..options }, devices))
}

/// The fusion method, its probability thresholds (checked against the estimates' `stages`) and
/// the depth mask.
pub(crate) fn fusion_settings(f: &FusionArgs, stages: usize) -> Result<(FusionMethod, Vec<f32>, DepthMask)> {
    let prob_thresholds = parse_prob_thresholds(&f.prob_thresholds)?;
    let method = match f.fusion {
        Fusion::Gipuma => FusionMethod::Gipuma(GipumaOptions {
            prob_thresholds: prob_thresholds.clone(),
            disp_thresh: f.disp_thresh,
            num_consistent: f.num_consistent,
            normal_thresh_deg: f.normal_thresh,
        }),
        Fusion::Consistency => FusionMethod::Consistency(ConsistencyOptions {
            prob_thresholds: prob_thresholds.clone(),
            min_views: f.min_views,
            reproj_px: f.reproj_px,
            rel_depth: f.rel_depth,
        }),
    };
    method.validate_for_stages(stages)?;
    let mask = DepthMask { range_end_intervals: f.range_end_mask, crop_to_volume: !f.no_volume_crop };
    mask.validate()?;
    Ok((method, prob_thresholds, mask))
}

pub(crate) fn ply_format(f: &FusionArgs) -> PlyFormat {
    if f.ascii {
        PlyFormat::Ascii
    } else {
        PlyFormat::BinaryLittleEndian
    }
}

pub(crate) fn init_threads(threads: usize) -> Result<()> {
    cdsmvs::limits::init_thread_pool(threads)?;
    Ok(())
}

pub(crate) fn check_out(out: &Path) -> Result<()> {
    Ok(cdsmvs::io::outputs::check_output_file("--out", out)?)
}

pub(crate) fn open_scene(
    path: &Path,
    numdepth: u32,
    bbox_margin: f64,
    masks: Option<&Path>,
) -> Result<Scene> {
    let options = cdsmvs::scene::SceneOptions {
        numdepth,
        bbox_margin,
        masks: masks.map(Path::to_path_buf),
        ..Default::default()
    };
    Ok(Scene::open(path, &options)?)
}

/// `--refs i,j,..` as view indices, each once (all views without it).
pub(crate) fn parse_refs(refs: Option<&str>, scene: &Scene) -> Result<Vec<usize>> {
    Ok(cdsmvs::pipeline::parse_refs(refs, scene.views.len())?)
}

/// The binary, not the library, reads the environment: where the binary is and the working
/// directory, for the searches of the models and of ONNX Runtime.
fn install_location() -> (Option<PathBuf>, Option<PathBuf>) {
    (std::env::current_exe().ok(), std::env::current_dir().ok())
}

/// `--ort-library`, else `ORT_DYLIB_PATH`, else the search beside this binary (docs/install.md).
fn onnxruntime_library(e: &EngineArgs) -> Result<PathBuf> {
    let env = std::env::var_os("ORT_DYLIB_PATH").filter(|v| !v.is_empty()).map(PathBuf::from);
    let explicit = e.ort_library.clone().or(env);
    let (exe, cwd) = install_location();
    let search = OrtSearch { exe: exe.as_deref(), cwd: cwd.as_deref() };
    Ok(find_onnxruntime(explicit.as_deref(), &search)?)
}

pub(crate) fn open_models(e: &EngineArgs) -> Result<(PathBuf, ModelSet)> {
    let (exe, cwd) = install_location();
    let fetched = crate::models::fetched_root();
    let search = ModelsSearch {
        exe: exe.as_deref(),
        cwd: cwd.as_deref(),
        fetched: fetched.as_deref(),
        ..ModelsSearch::default()
    };
    let dir = default_models_search(e.models.as_deref(), &search)?;
    let models = ModelSet::open(&dir)?;
    tracing::info!(models = %dir.display(), checkpoint = %models.manifest.checkpoint, "models");
    Ok((dir, models))
}

pub(crate) fn progress_bar(len: usize, quiet: bool, what: &str) -> ProgressBar {
    let bar = if quiet { ProgressBar::hidden() } else { ProgressBar::new(len as u64) };
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{spinner}} {what} [{{bar:30}}] {{pos}}/{{len}} {{msg}} ({{elapsed}}, eta {{eta}})"
        ))
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar
}
