//! `cdsmvs-run SCENE --out fused.ply`: depth maps for every view of a scene, then one fused cloud.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use cdsmvs::engine::{BackendKind, Engine, EngineOptions, Resolution};
use cdsmvs::fusion::{
    fuse, parse_prob_thresholds, ConsistencyOptions, FusionMethod, FusionView, GipumaOptions,
};
use cdsmvs::io::colmap_workspace::{write_colmap_workspace, ColmapWorkspaceOptions};
use cdsmvs::io::models::ModelSet;
use cdsmvs::io::ply::{write_ply, PlyFormat};
use cdsmvs::onnx::Device;
use cdsmvs::pipeline::{
    for_each_estimate, fusion_view_masked, median_depth, write_depth_outputs, DepthMask, LoadOptions,
};
use cdsmvs::scene::Scene;
use clap::{Parser, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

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
#[derive(Debug, Parser)]
#[command(name = "cdsmvs-run", version, about, long_about = None)]
struct Cli {
    /// Scene folder in the MVSNet layout: images/, cams/*_cam.txt and pair.txt.
    scene: PathBuf,
    /// Where to write the fused point cloud (PLY with normals and colours).
    #[arg(long, default_value = "fused.ply")]
    out: PathBuf,
    /// Also write each view's depth (PFM and EXR), confidences and a colourised depth PNG here.
    #[arg(long)]
    depth_dir: Option<PathBuf>,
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
    /// Threads for ONNX Runtime and the Rust side (0: one per core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Softmax temperature of the dynamic convolutions (must match the exported graphs).
    #[arg(long, default_value_t = 0.01)]
    temperature: f64,
    /// Only these reference views (comma-separated view indices); default all.
    #[arg(long)]
    refs: Option<String>,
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
    /// Middlebury: grow the README's bounding box by this fraction of its size on each side; the
    /// grown box gives the depth ranges and the volume fused points are kept in.
    #[arg(long, default_value_t = 0.02)]
    bbox_margin: f64,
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
    /// Also write a COLMAP dense workspace (depth and normal maps in COLMAP's .bin format) here.
    #[arg(long)]
    colmap_workspace: Option<PathBuf>,
    /// The ONNX Runtime library to load [default: ORT_DYLIB_PATH, the project's .venv, system paths].
    #[arg(long)]
    ort_library: Option<PathBuf>,
    /// How the network is computed: native (the engine's AVX-512 kernels), onnx (the exported
    /// graphs through ONNX Runtime) or auto (native where the CPU has AVX-512).
    #[arg(long, default_value = "auto")]
    backend: BackendKind,
    /// Where the network runs: cpu, cuda[:N], tensorrt[:N], openvino or coreml; a list of GPUs
    /// (cuda:0,1) deals the reference views over them, one engine each.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Trade time for peak memory: on, off, or auto (on above 1 MP network inputs).
    #[arg(long, value_enum, default_value_t = Lean::Auto)]
    lean_memory: Lean,
    /// Load views in turn instead of the next one while the current one is estimated.
    #[arg(long)]
    no_prefetch: bool,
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
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}

fn run(cli: Cli) -> Result<()> {
    let resolution = match (&cli.size, cli.pad) {
        (Some(_), true) => {
            bail!("--size and --pad exclude each other: --size resizes, --pad keeps the pixels")
        }
        (Some(s), false) => {
            let (w, h) = parse_size(s)?;
            Resolution::Exact(w, h)
        }
        (None, true) => Resolution::Pad { max_size: Some(cli.max_size) },
        (None, false) => Resolution::MaxSize(cli.max_size),
    };
    let options = EngineOptions {
        views: cli.views,
        numdepth: cli.numdepth,
        ndepths: parse_list("ndepths", &cli.ndepths)?,
        ratios: parse_list("ratios", &cli.ratios)?,
        interval_scale: cli.interval_scale,
        resolution,
        threads: cli.threads,
        temperature: cli.temperature,
        // The binary, not the library, reads the environment.
        ort_library: cli
            .ort_library
            .clone()
            .or_else(|| std::env::var_os("ORT_DYLIB_PATH").map(PathBuf::from)),
        backend: cli.backend,
        device: Device::Cpu,
        lean_memory: match cli.lean_memory {
            Lean::Auto => None,
            Lean::On => Some(true),
            Lean::Off => Some(false),
        },
    };
    let devices = Device::parse_list(&cli.device)?;
    for &device in &devices {
        EngineOptions { device, ..options.clone() }.validate()?;
    }
    let prob_thresholds = parse_prob_thresholds(&cli.prob_thresholds)?;
    let method = match cli.fusion {
        Fusion::Gipuma => FusionMethod::Gipuma(GipumaOptions {
            prob_thresholds: prob_thresholds.clone(),
            disp_thresh: cli.disp_thresh,
            num_consistent: cli.num_consistent,
            normal_thresh_deg: cli.normal_thresh,
        }),
        Fusion::Consistency => FusionMethod::Consistency(ConsistencyOptions {
            prob_thresholds: prob_thresholds.clone(),
            min_views: cli.min_views,
            reproj_px: cli.reproj_px,
            rel_depth: cli.rel_depth,
        }),
    };
    method.validate()?;
    let mask = DepthMask { range_end_intervals: cli.range_end_mask, crop_to_volume: !cli.no_volume_crop };
    mask.validate()?;
    if cli.threads > 0 {
        rayon::ThreadPoolBuilder::new().num_threads(cli.threads).build_global().ok();
    }
    if let Some(parent) = cli.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        if !parent.is_dir() {
            bail!("--out {}: folder {} does not exist", cli.out.display(), parent.display());
        }
    }

    let scene = Scene::open(
        &cli.scene,
        &cdsmvs::scene::SceneOptions {
            numdepth: cli.numdepth,
            bbox_margin: cli.bbox_margin,
            ..Default::default()
        },
    )?;
    let refs: Vec<usize> = match &cli.refs {
        None => (0..scene.views.len()).collect(),
        Some(text) => {
            let mut v = Vec::new();
            for t in text.split(',') {
                let i: usize = t
                    .trim()
                    .parse()
                    .with_context(|| format!("--refs {text:?}: {t:?} is not a view index"))?;
                if i >= scene.views.len() {
                    bail!(
                        "--refs: view index {i} is out of range (the scene has {} views)",
                        scene.views.len()
                    );
                }
                v.push(i);
            }
            v
        }
    };
    let models_dir = cli.models.clone().unwrap_or_else(ModelSet::default_dir);
    let models = ModelSet::open(&models_dir)?;
    tracing::info!(models = %models_dir.display(), checkpoint = %models.manifest.checkpoint, "models");
    let engines = devices
        .iter()
        .map(|&device| Engine::new(models.clone(), EngineOptions { device, ..options.clone() }))
        .collect::<cdsmvs::Result<Vec<Engine>>>()?;

    let t0 = Instant::now();
    let bar = if cli.quiet { ProgressBar::hidden() } else { ProgressBar::new(refs.len() as u64) };
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} depth maps [{bar:30}] {pos}/{len} {msg} ({elapsed}, eta {eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let mut views: Vec<FusionView> = Vec::with_capacity(refs.len());
    let mut fused_index = Vec::with_capacity(refs.len());
    let load = LoadOptions { prefetch: !cli.no_prefetch, ..LoadOptions::default() };
    // Depth outputs are written (and synced) by a second thread while the next view is
    // estimated; the bounded queue holds at most two estimates.
    let (tx, rx) = std::sync::mpsc::sync_channel::<(String, cdsmvs::engine::DepthEstimate)>(2);
    let writer_dir = cli.depth_dir.clone();
    let writer = std::thread::spawn(move || -> cdsmvs::Result<()> {
        let Some(dir) = writer_dir else { return Ok(()) };
        for (name, est) in rx {
            let t = Instant::now();
            write_depth_outputs(&dir, &name, &est)?;
            tracing::debug!(view = %name, seconds = t.elapsed().as_secs_f64(), "depth outputs written");
        }
        Ok(())
    });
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
        fused_index.push(r);
        // A closed queue means the writer stopped on an error, which is reported below.
        if cli.depth_dir.is_some() && tx.send((name, est)).is_err() {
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
        bail!("no view of {} could be estimated (every view lacks source views)", cli.scene.display());
    }
    let depth_secs = t0.elapsed().as_secs_f64();

    // Pairs for fusion in the fused views' own numbering: all other fused views (fusibile's rule).
    let cloud = fuse(&views, None, &method)?;
    let format = if cli.ascii { PlyFormat::Ascii } else { PlyFormat::BinaryLittleEndian };
    write_ply(&cli.out, &cloud, format)?;
    if let Some(ws) = &cli.colmap_workspace {
        let opts = ColmapWorkspaceOptions { prob_thresholds, ..Default::default() };
        write_colmap_workspace(ws, &views, &opts)?;
    }
    if !cli.quiet {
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

fn main() -> ExitCode {
    let cli = Cli::parse();
    init_logging(cli.verbose);
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
