//! `cdsmvs-run SCENE --out fused.ply`: depth maps for every view of a scene, then one fused cloud;
//! `cdsmvs-run estimate` / `cdsmvs-run fuse`: the same in two resumable stages over a depth store.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use cdsmvs::engine::{BackendKind, Engine, EngineOptions, Resolution, WarpPath};
use cdsmvs::fusion::streaming::{fuse_gipuma_streaming, ViewSource};
use cdsmvs::fusion::{
    fuse, parse_prob_thresholds, ConsistencyOptions, FusionMethod, FusionView, GipumaOptions,
};
use cdsmvs::io::colmap_workspace::{write_colmap_workspace, ColmapWorkspaceOptions};
use cdsmvs::io::models::ModelSet;
use cdsmvs::io::ply::{write_ply, PlyFormat};
use cdsmvs::io::ply_stream::PlyStream;
use cdsmvs::onnx::Device;
use cdsmvs::pipeline::{
    for_each_estimate, fusion_view_masked, median_depth, write_depth_outputs, DepthMask, LoadOptions,
};
use cdsmvs::scene::Scene;
use cdsmvs::store::{
    estimate_views, file_stems, DepthStore, EstimateSettings, Shard, StoredViews, ViewOutcome,
};
use clap::{Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

mod oom;

/// Out of memory is a named error, not an abort (see [`oom`]).
#[global_allocator]
static ALLOCATOR: oom::ExitOnOom = oom::ExitOnOom;

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Lean {
    Auto,
    On,
    Off,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Fusion {
    /// Gipuma / fusibile: disparity-space check against every other view, used-pixel marking.
    Gipuma,
    /// MVSNet-style geometric consistency: reprojection and relative depth checks.
    Consistency,
}

/// CDS-MVSNet multi-view stereo: calibrated photographs to depth maps to a fused point cloud.
///
/// `cdsmvs-run SCENE --out fused.ply` does everything in one run. For large scenes, resumable
/// runs and several machines: `cdsmvs-run estimate SCENE --work DIR [--shard K/N]` writes a depth
/// store, `cdsmvs-run fuse SCENE --work DIR --out fused.ply` fuses from it.
#[derive(Debug, Parser)]
#[command(name = "cdsmvs-run", version, about, long_about = None)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Estimate depth maps into a depth store (resumes: views whose record matches are skipped).
    Estimate(EstimateCmd),
    /// Fuse the depth maps of a depth store into one cloud, in bounded memory.
    Fuse(FuseCmd),
}

/// The one-shot run: estimate every view in memory, then fuse against all other views.
#[derive(Debug, Args)]
struct RunArgs {
    /// Scene folder in the MVSNet layout: images/, cams/*_cam.txt and pair.txt.
    #[arg(required = true)]
    scene: Option<PathBuf>,
    /// Where to write the fused point cloud (PLY with normals and colours).
    #[arg(long, default_value = "fused.ply")]
    out: PathBuf,
    /// Also write each view's depth (PFM and EXR), confidences and a colourised depth PNG here,
    /// named by the image's stem.
    #[arg(long)]
    depth_dir: Option<PathBuf>,
    /// Also write a COLMAP dense workspace (depth and normal maps in COLMAP's .bin format) here.
    #[arg(long)]
    colmap_workspace: Option<PathBuf>,
    #[command(flatten)]
    engine: EngineArgs,
    #[command(flatten)]
    fusion: FusionArgs,
    #[command(flatten)]
    common: CommonArgs,
}

#[derive(Debug, Args)]
struct EstimateCmd {
    /// Scene folder (as for the one-shot run).
    scene: PathBuf,
    /// The depth store folder (created when absent; shared by every shard).
    #[arg(long)]
    work: PathBuf,
    /// Only shard K of N (K from 0 to N-1): every N-th view of the run, starting at the K-th.
    #[arg(long)]
    shard: Option<String>,
    /// The store was made with other settings: take this run's and recompute every view.
    #[arg(long)]
    restart: bool,
    #[command(flatten)]
    engine: EngineArgs,
    #[command(flatten)]
    common: CommonArgs,
}

#[derive(Debug, Args)]
struct FuseCmd {
    /// Scene folder the store was estimated from.
    scene: PathBuf,
    /// The depth store folder.
    #[arg(long)]
    work: PathBuf,
    /// Where to write the fused point cloud.
    #[arg(long, default_value = "fused.ply")]
    out: PathBuf,
    /// Check each view against its K best neighbours in the scene's view ranking.
    #[arg(long, default_value_t = DEFAULT_NEIGHBOURS)]
    neighbours: usize,
    /// Check each view against every other view (the one-shot run's fusion; all views in memory).
    #[arg(long)]
    all_views: bool,
    /// Memory for cached depth maps, e.g. 2G or 512M [default: a quarter of RAM, at most 2G].
    #[arg(long)]
    max_memory: Option<String>,
    /// Only these reference views (comma-separated view indices); default all.
    #[arg(long)]
    refs: Option<String>,
    #[command(flatten)]
    fusion: FusionArgs,
    #[command(flatten)]
    common: CommonArgs,
}

/// Default `fuse --neighbours` (measured on DTU scan24; see the README).
const DEFAULT_NEIGHBOURS: usize = 24;

/// Everything that changes an estimate (recorded in the depth store), and where the models are.
#[derive(Debug, Args)]
struct EngineArgs {
    /// Folder of exported ONNX graphs with manifest.json [default: the project's models/].
    #[arg(long)]
    models: Option<PathBuf>,
    /// Views per depth map, the reference included.
    #[arg(long, default_value_t = 5)]
    views: usize,
    /// Number of base depth hypotheses spanning each view's depth range.
    #[arg(long, default_value_t = 192)]
    numdepth: u32,
    /// Hypotheses per cascade stage, coarse to fine (each a multiple of 8).
    #[arg(long, default_value = "48,32,8")]
    ndepths: String,
    /// Hypothesis spacing per stage in base intervals (stage 1 spans the whole range).
    #[arg(long, default_value = "4,1.5,0.75")]
    ratios: String,
    /// Factor on the cam files' depth interval (DTU's evaluation uses 1.06).
    #[arg(long, default_value_t = 1.0)]
    interval_scale: f64,
    /// Exact network input size WxH (multiples of 64); overrides --max-size.
    #[arg(long)]
    size: Option<String>,
    /// Scale images down so the long side is at most this, then to multiples of 64.
    #[arg(long, default_value_t = 1600)]
    max_size: u32,
    /// Keep the pixels: pad to multiples of 64 instead of resizing (still scaled down past --max-size).
    #[arg(long)]
    pad: bool,
    /// Softmax temperature of the dynamic convolutions (must match the exported graphs).
    #[arg(long, default_value_t = 0.01)]
    temperature: f64,
    /// Only these reference views (comma-separated view indices); default all.
    #[arg(long)]
    refs: Option<String>,
    /// Middlebury: grow the README's bounding box by this fraction of its size on each side; the
    /// grown box gives the depth ranges and the volume fused points are kept in.
    #[arg(long, default_value_t = 0.02)]
    bbox_margin: f64,
    /// Largest image accepted, in pixels (checked from the header before decoding; 0: no limit).
    #[arg(long, default_value_t = cdsmvs::io::images::DEFAULT_MAX_IMAGE_PIXELS)]
    max_image_pixels: u64,
    /// The ONNX Runtime library to load [default: ORT_DYLIB_PATH, the project's .venv, system paths].
    #[arg(long)]
    ort_library: Option<PathBuf>,
    /// How the network is computed: native (the engine's AVX-512 or AVX2 kernels), onnx (the
    /// exported graphs through ONNX Runtime) or auto (native where the CPU has AVX-512 or AVX2+FMA).
    #[arg(long, default_value = "auto")]
    backend: BackendKind,
    /// Instruction set of the native kernels: auto (the best the CPU has), avx512, avx2 or
    /// portable; one the CPU lacks is an error.
    #[arg(long, default_value = "auto")]
    cpu_level: cdsmvs::native::CpuLevel,
    /// Precision of the native convolutions: fp32, or bf16 (bf16 weights and inputs, fp32
    /// accumulation; CPUs with AVX512_BF16, native backend; see docs/precision.md).
    #[arg(long, default_value = "fp32")]
    precision: cdsmvs::native::Precision,
    /// Where the network runs: `cpu`, `cuda[:N]`, `tensorrt[:N]`, `openvino` or `coreml`; a list of GPUs
    /// (cuda:0,1) deals the reference views over them, one engine each (one-shot runs; give each
    /// `estimate` shard its own device).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Where the warping and cost volumes are computed: graph (the device path: the stages as
    /// graphs on the device, nothing large crosses the bus; needs the onnx backend), host (the
    /// engine's Rust kernels) or auto (graph on cuda, tensorrt and coreml).
    #[arg(long, default_value = "auto")]
    warp: WarpPath,
    /// Trade time for peak memory: on, off, or auto (on above 1 MP network inputs).
    #[arg(long, value_enum, default_value_t = Lean::Auto)]
    lean_memory: Lean,
    /// Load views in turn instead of the next one while the current one is estimated.
    #[arg(long)]
    no_prefetch: bool,
}

/// Fusion settings (none of them changes the depth store).
#[derive(Debug, Args)]
struct FusionArgs {
    /// Fusion method.
    #[arg(long, value_enum, default_value_t = Fusion::Gipuma)]
    fusion: Fusion,
    /// Per-stage confidence a pixel needs to be fused (one value or three, comma-separated).
    #[arg(long, default_value = "0,0,0")]
    prob_thresholds: String,
    /// Drop depths within this many base intervals of either end of a view's depth range before
    /// fusion (a surface beyond the range is estimated at the clamp); 0: off.
    #[arg(long, default_value_t = 1.0)]
    range_end_mask: f64,
    /// Keep depths outside the scene's volume (Middlebury: the README box plus --bbox-margin).
    #[arg(long)]
    no_volume_crop: bool,
    /// Gipuma: largest disparity difference (pixels, f*baseline/depth) for two views to agree.
    #[arg(long, default_value_t = 0.1)]
    disp_thresh: f32,
    /// Gipuma: other views that must agree for a point to be kept.
    #[arg(long, default_value_t = 2)]
    num_consistent: usize,
    /// Gipuma: largest angle between normals (degrees) for two views to agree; off by default.
    #[arg(long)]
    normal_thresh: Option<f32>,
    /// Consistency: largest reprojection error in pixels.
    #[arg(long, default_value_t = 1.0)]
    reproj_px: f32,
    /// Consistency: largest relative depth difference.
    #[arg(long, default_value_t = 0.01)]
    rel_depth: f32,
    /// Consistency: source views that must agree.
    #[arg(long, default_value_t = 3)]
    min_views: usize,
    /// Write the PLY as ASCII instead of binary little-endian.
    #[arg(long)]
    ascii: bool,
}

#[derive(Debug, Args)]
struct CommonArgs {
    /// Threads for ONNX Runtime and the Rust side (0: one per core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// More log output (-v info, -vv debug); RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count)]
    verbose: u8,
    /// No progress bar or summary.
    #[arg(short, long)]
    quiet: bool,
}

fn parse_list<T: std::str::FromStr, const N: usize>(name: &str, text: &str) -> Result<[T; N]> {
    let vals: Vec<T> = text
        .split(',')
        .map(|s| s.trim().parse::<T>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| anyhow::anyhow!("--{name} {text:?}: expected {N} comma-separated numbers"))?;
    vals.try_into().map_err(|_| anyhow::anyhow!("--{name} {text:?}: expected exactly {N} values"))
}

fn parse_size(text: &str) -> Result<(u32, u32)> {
    let (w, h) = text
        .to_ascii_lowercase()
        .split_once('x')
        .and_then(|(w, h)| Some((w.trim().parse::<u32>().ok()?, h.trim().parse::<u32>().ok()?)))
        .with_context(|| format!("--size {text:?}: expected WxH, e.g. 640x512"))?;
    Ok((w, h))
}

fn init_logging(verbose: u8) {
    let default = match verbose {
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    use std::io::IsTerminal;
    let ansi = std::io::stderr().is_terminal();
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(ansi)
        .try_init();
}

/// The engine options of `e` and the devices `--device` names (the options' `device` is the
/// first; each device's options are validated).
fn engine_options(e: &EngineArgs, threads: usize) -> Result<(EngineOptions, Vec<Device>)> {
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
        // The binary, not the library, reads the environment.
        ort_library: e.ort_library.clone().or_else(|| std::env::var_os("ORT_DYLIB_PATH").map(PathBuf::from)),
        backend: e.backend,
        cpu_level: e.cpu_level,
        precision: e.precision,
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
        cdsmvs::io::elf_check::check_onnxruntime_library(lib)?;
    }
    cdsmvs::io::images::set_max_image_pixels(e.max_image_pixels);
    let first = devices.first().copied().unwrap_or(Device::Cpu);
    Ok((EngineOptions { device: first, ..options }, devices))
}

/// The fusion method, its probability thresholds (checked against the estimates' `stages`) and
/// the depth mask.
fn fusion_settings(f: &FusionArgs, stages: usize) -> Result<(FusionMethod, Vec<f32>, DepthMask)> {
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

fn ply_format(f: &FusionArgs) -> PlyFormat {
    if f.ascii {
        PlyFormat::Ascii
    } else {
        PlyFormat::BinaryLittleEndian
    }
}

fn init_threads(threads: usize) -> Result<()> {
    cdsmvs::limits::init_thread_pool(threads)?;
    Ok(())
}

fn check_out(out: &std::path::Path) -> Result<()> {
    Ok(cdsmvs::io::outputs::check_output_file("--out", out)?)
}

fn open_scene(path: &std::path::Path, numdepth: u32, bbox_margin: f64) -> Result<Scene> {
    let options = cdsmvs::scene::SceneOptions { numdepth, bbox_margin, ..Default::default() };
    Ok(Scene::open(path, &options)?)
}

/// `--refs i,j,..` as view indices, each once (all views without it).
fn parse_refs(refs: Option<&str>, scene: &Scene) -> Result<Vec<usize>> {
    Ok(cdsmvs::pipeline::parse_refs(refs, scene.views.len())?)
}

fn open_models(e: &EngineArgs) -> Result<(PathBuf, ModelSet)> {
    let dir = e.models.clone().unwrap_or_else(ModelSet::default_dir);
    let models = ModelSet::open(&dir)?;
    tracing::info!(models = %dir.display(), checkpoint = %models.manifest.checkpoint, "models");
    Ok((dir, models))
}

fn progress_bar(len: usize, quiet: bool, what: &str) -> ProgressBar {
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

/// `--max-memory`: `N`, `NK`, `NM` or `NG` bytes.
fn parse_bytes(text: &str) -> Result<usize> {
    let t = text.trim().to_ascii_uppercase();
    let t = t.strip_suffix('B').unwrap_or(&t);
    let (num, shift) = match t.chars().last() {
        Some('K') => (&t[..t.len() - 1], 10),
        Some('M') => (&t[..t.len() - 1], 20),
        Some('G') => (&t[..t.len() - 1], 30),
        _ => (t, 0),
    };
    let v: f64 =
        num.trim().parse().ok().filter(|v: &f64| v.is_finite() && *v > 0.0).with_context(|| {
            format!("--max-memory {text:?}: expected a size such as 2G, 512M or 1500000000")
        })?;
    Ok((v * (1u64 << shift) as f64) as usize)
}

/// A quarter of the machine's memory, at most 2 GiB (1 GiB where it cannot be read).
fn default_max_memory() -> usize {
    let total_kb = std::fs::read_to_string("/proc/meminfo").ok().and_then(|t| {
        t.lines().find(|l| l.starts_with("MemTotal:"))?.split_whitespace().nth(1)?.parse::<usize>().ok()
    });
    match total_kb {
        Some(kb) => (kb * 1024 / 4).min(2 << 30),
        None => 1 << 30,
    }
}

fn run_oneshot(cli: RunArgs) -> Result<()> {
    let scene_path = cli.scene.clone().context("SCENE is required")?;
    let (options, devices) = engine_options(&cli.engine, cli.common.threads)?;
    let (method, prob_thresholds, mask) = fusion_settings(&cli.fusion, options.ndepths.len())?;
    init_threads(cli.common.threads)?;
    check_out(&cli.out)?;
    for (opt, dir) in [("--depth-dir", &cli.depth_dir), ("--colmap-workspace", &cli.colmap_workspace)] {
        dir.as_deref().map(|d| cdsmvs::io::outputs::check_output_dir(opt, d)).transpose()?;
    }

    let scene = open_scene(&scene_path, cli.engine.numdepth, cli.engine.bbox_margin)?;
    if let Some(limit) = cdsmvs::limits::memory_limit() {
        cdsmvs::limits::check_memory(&options, &scene, limit)?;
    }
    let refs = parse_refs(cli.engine.refs.as_deref(), &scene)?;
    let (_, models) = open_models(&cli.engine)?;
    let engines = devices
        .iter()
        .map(|&device| Engine::new(models.clone(), EngineOptions { device, ..options.clone() }))
        .collect::<cdsmvs::Result<Vec<Engine>>>()?;
    let stems = file_stems(&scene);

    let t0 = Instant::now();
    let bar = progress_bar(refs.len(), cli.common.quiet, "depth maps");
    let mut views: Vec<FusionView> = Vec::with_capacity(refs.len());
    let load = LoadOptions { prefetch: !cli.engine.no_prefetch, ..LoadOptions::default() };
    // Depth outputs are written (and synced) by a second thread while the next view is
    // estimated; the bounded queue holds at most two estimates.
    let (tx, rx) = std::sync::mpsc::sync_channel::<(String, cdsmvs::engine::DepthEstimate)>(2);
    let writer_dir = cli.depth_dir.clone();
    let writer = std::thread::Builder::new()
        .name("cdsmvs-writer".into())
        .spawn(move || -> cdsmvs::Result<()> {
            let Some(dir) = writer_dir else { return Ok(()) };
            for (name, est) in rx {
                let t = Instant::now();
                write_depth_outputs(&dir, &name, &est)?;
                tracing::debug!(view = %name, seconds = t.elapsed().as_secs_f64(), "depth outputs written");
            }
            Ok(())
        })
        .context("could not start the depth-map writer thread")?;
    let estimated = for_each_estimate(&engines, &scene, &refs, load, |r, estimated| {
        let name = scene.views[r].name.clone();
        bar.set_message(name.clone());
        let (problem, est) = match estimated {
            Ok(p) => p,
            Err(cdsmvs::Error::Scene(msg)) if scene.pairs.get(r).is_none_or(|p| p.is_empty()) => {
                tracing::warn!("skipping view {name}: {msg}");
                bar.inc(1);
                return Ok(());
            }
            Err(e) => return Err(e),
        };
        tracing::info!(
            view = %name,
            seconds = est.timings.total,
            median_depth = median_depth(&est.depth).unwrap_or(0.0),
            "depth map"
        );
        views.push(fusion_view_masked(&scene, &problem, &est, &mask));
        // A closed queue means the writer stopped on an error, which is reported below.
        if cli.depth_dir.is_some() && tx.send((stems[r].clone(), est)).is_err() {
            return Err(cdsmvs::Error::Scene("the depth-map writer stopped".into()));
        }
        bar.inc(1);
        Ok(())
    });
    drop(tx);
    let written = writer.join().map_err(|_| anyhow::anyhow!("the depth-map writer thread panicked"))?;
    // A write error explains a stopped run better than the stop itself.
    written.context("writing depth maps")?;
    estimated?;
    bar.finish_and_clear();
    if views.is_empty() {
        bail!("no view of {} could be estimated (every view lacks source views)", scene_path.display());
    }
    let depth_secs = t0.elapsed().as_secs_f64();

    // Pairs for fusion in the fused views' own numbering: all other fused views (fusibile's rule).
    let cloud = fuse(&views, None, &method)?;
    write_ply(&cli.out, &cloud, ply_format(&cli.fusion))?;
    if let Some(ws) = &cli.colmap_workspace {
        let opts = ColmapWorkspaceOptions { prob_thresholds, ..Default::default() };
        write_colmap_workspace(ws, &views, &opts)?;
    }
    if !cli.common.quiet {
        eprint!("{}", cloud.summary);
        eprintln!(
            "{} depth maps in {:.1} s ({:.2} s each), {} points written to {}",
            views.len(),
            depth_secs,
            depth_secs / views.len() as f64,
            cloud.len(),
            cli.out.display()
        );
    }
    Ok(())
}

fn run_estimate(cmd: EstimateCmd) -> Result<()> {
    let shard = match &cmd.shard {
        Some(s) => s.parse::<Shard>()?,
        None => Shard::ALL,
    };
    let (options, devices) = engine_options(&cmd.engine, cmd.common.threads)?;
    if devices.len() > 1 {
        bail!(
            "--device {}: estimate runs on one device; start one `estimate --shard K/N` per device instead",
            cmd.engine.device
        );
    }
    init_threads(cmd.common.threads)?;
    let scene = open_scene(&cmd.scene, cmd.engine.numdepth, cmd.engine.bbox_margin)?;
    if let Some(limit) = cdsmvs::limits::memory_limit() {
        cdsmvs::limits::check_memory(&options, &scene, limit)?;
    }
    let refs = shard.select(&parse_refs(cmd.engine.refs.as_deref(), &scene)?);
    let (models_dir, models) = open_models(&cmd.engine)?;
    let settings = EstimateSettings::new(&options, &models_dir, cmd.engine.bbox_margin)?;
    let store = DepthStore::create(&cmd.work, &settings, cmd.restart)?;
    let engine = Engine::new(models, options)?;

    let t0 = Instant::now();
    let bar = progress_bar(refs.len(), cmd.common.quiet, &format!("shard {shard}"));
    let load = LoadOptions { prefetch: !cmd.engine.no_prefetch, ..LoadOptions::default() };
    let report = estimate_views(&engine, &scene, &store, &settings, &refs, load, |r, o| {
        let name = &scene.views[r].name;
        bar.set_message(name.clone());
        match o {
            ViewOutcome::Recomputed { reason, .. } => {
                tracing::info!(view = %name, "recomputed: {reason}")
            }
            ViewOutcome::Estimated { seconds } => tracing::info!(view = %name, seconds, "depth map"),
            _ => tracing::debug!(view = %name, outcome = ?o, "view"),
        }
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    if !cmd.common.quiet {
        eprintln!(
            "shard {shard}: {} views: {} skipped (record matches), {} estimated, {} recomputed (stale), {} done \
             by another process, {} without source views; {:.1} s; store {}",
            refs.len(),
            report.skipped,
            report.estimated,
            report.recomputed,
            report.done_elsewhere,
            report.no_sources,
            t0.elapsed().as_secs_f64(),
            cmd.work.display()
        );
    }
    Ok(())
}

fn run_fuse(cmd: FuseCmd) -> Result<()> {
    // The store's estimates have the cascade's three stages.
    let (method, _, mask) = fusion_settings(&cmd.fusion, 3)?;
    if cmd.neighbours == 0 && !cmd.all_views {
        bail!("--neighbours 0: each view needs at least one neighbour to be checked against (default {DEFAULT_NEIGHBOURS})");
    }
    let max_memory = match &cmd.max_memory {
        Some(t) => parse_bytes(t)?,
        None => default_max_memory(),
    };
    init_threads(cmd.common.threads)?;
    check_out(&cmd.out)?;
    // Views come and go from the cache: hand their buffers back to the system when freed, so the
    // process's memory stays that of the cache (glibc would otherwise keep them in its heaps).
    cdsmvs::onnx::runtime::release_large_frees(1 << 20);
    let (store, settings) = DepthStore::open(&cmd.work)?;
    let scene = open_scene(&cmd.scene, settings.numdepth, settings.bbox_margin)?;
    let refs = parse_refs(cmd.refs.as_deref(), &scene)?;
    let stored = StoredViews::open(&store, &settings, &scene, &refs, mask)?;
    let t0 = Instant::now();
    let format = ply_format(&cmd.fusion);
    let neighbours = (!cmd.all_views).then_some(cmd.neighbours);
    let (points, summary) = match (&method, neighbours) {
        (FusionMethod::Gipuma(opts), Some(_)) => {
            let others = stored.neighbours(&scene, neighbours);
            let mut ply = PlyStream::create(&cmd.out, format)?;
            let (summary, stats) = fuse_gipuma_streaming(&stored, &others, opts, max_memory, |p| {
                ply.write(p.points, p.normals, p.colors)
            })?;
            tracing::info!(
                loads = stats.loads,
                peak_cache_mb = stats.peak_cache_bytes >> 20,
                peak_mark_mb = stats.peak_mark_bytes >> 20,
                "streaming fusion"
            );
            (ply.finish()?, summary)
        }
        _ => {
            // All views in memory: the one-shot run's fusion (and consistency fusion, which has no
            // streaming form yet).
            let views: Vec<FusionView> =
                (0..stored.len()).map(|i| stored.load(i)).collect::<cdsmvs::Result<_>>()?;
            let pairs = neighbours.map(|_| stored.neighbours(&scene, neighbours));
            let cloud = fuse(&views, pairs.as_deref(), &method)?;
            write_ply(&cmd.out, &cloud, format)?;
            (cloud.len(), cloud.summary)
        }
    };
    if !cmd.common.quiet {
        eprint!("{summary}");
        eprintln!(
            "{} views fused in {:.1} s, {points} points written to {}",
            stored.len(),
            t0.elapsed().as_secs_f64(),
            cmd.out.display()
        );
    }
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        None => run_oneshot(cli.run),
        Some(Command::Estimate(cmd)) => run_estimate(cmd),
        Some(Command::Fuse(cmd)) => run_fuse(cmd),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    init_logging(match &cli.command {
        None => cli.run.common.verbose,
        Some(Command::Estimate(c)) => c.common.verbose,
        Some(Command::Fuse(c)) => c.common.verbose,
    });
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
