//! `cdsmvs-run SCENE --out fused.ply`: every view estimated in memory, then fused against all
//! other views.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use cdsmvs::engine::{Engine, EngineOptions};
use cdsmvs::fusion::{fuse, fuse_with_tracks, FusionView};
use cdsmvs::io::colmap_sparse::{self, SparseModelOptions};
use cdsmvs::io::colmap_workspace::{
    write_colmap_workspace, write_fused_with_visibility, ColmapWorkspaceOptions,
};
use cdsmvs::io::outputs::{check_outputs, Inputs, Output};
use cdsmvs::io::ply::write_ply;
use cdsmvs::pipeline::depth_output_paths;
use cdsmvs::pipeline::{
    for_each_estimate, fusion_view_masked, median_depth, write_depth_outputs, LoadOptions,
};
use cdsmvs::store::file_stems;
use clap::Args;

use crate::args::{
    check_out, engine_options, fusion_settings, init_threads, open_models, open_scene, parse_refs,
    ply_format, progress_bar, CommonArgs, EngineArgs, FusionArgs,
};

/// The one-shot run: estimate every view in memory, then fuse against all other views.
#[derive(Debug, Args)]
pub(crate) struct RunArgs {
    /// Scene folder, its kind detected: an MVSNet folder (images/, cams/*_cam.txt, optional
    /// pair.txt), a COLMAP model (the project folder, sparse/, sparse/N/ or the model folder, with
    /// its images) or a Middlebury set (NAME_par.txt); see docs/colmap-input.md.
    #[arg(required = true)]
    pub(crate) scene: Option<PathBuf>,
    /// Where to write the fused point cloud (PLY with normals and colours).
    #[arg(long, default_value = "fused.ply")]
    pub(crate) out: PathBuf,
    /// Also write each view's depth (PFM and EXR), confidences and a colourised depth PNG here,
    /// named by the image's stem.
    #[arg(long)]
    pub(crate) depth_dir: Option<PathBuf>,
    /// Also write a COLMAP dense workspace (depth and normal maps in COLMAP's .bin format, images
    /// under their own names, fused.ply with fused.ply.vis for COLMAP's meshers) here.
    #[arg(long)]
    pub(crate) colmap_workspace: Option<PathBuf>,
    /// Also write the fused cloud as a COLMAP sparse model here (cameras.bin, images.bin,
    /// points3D.bin with tracks, points3D.ply with normals): initial points for Gaussian splatting.
    #[arg(long)]
    pub(crate) sparse_out: Option<PathBuf>,
    /// At most this many points in --sparse-out (evenly thinned, deterministic) [default: all].
    #[arg(long)]
    pub(crate) sparse_max_points: Option<usize>,
    /// Also write a self-contained HTML report of the run here (scene, options, models, per-view
    /// depth and confidence thumbnails, histograms, points per view, time per part, warnings).
    #[arg(long)]
    pub(crate) report: Option<PathBuf>,
    #[command(flatten)]
    pub(crate) engine: EngineArgs,
    #[command(flatten)]
    pub(crate) fusion: FusionArgs,
    #[command(flatten)]
    pub(crate) common: CommonArgs,
}

pub(crate) fn run(cli: RunArgs) -> Result<()> {
    let scene_path = cli.scene.clone().context("SCENE is required")?;
    let (options, devices) = engine_options(&cli.engine, cli.common.threads)?;
    let (method, prob_thresholds, mask) = fusion_settings(&cli.fusion, options.ndepths.len())?;
    init_threads(cli.common.threads)?;
    check_out(&cli.out)?;
    for (opt, dir) in [
        ("--depth-dir", &cli.depth_dir),
        ("--colmap-workspace", &cli.colmap_workspace),
        ("--sparse-out", &cli.sparse_out),
    ] {
        dir.as_deref().map(|d| cdsmvs::io::outputs::check_output_dir(opt, d)).transpose()?;
    }
    let sparse_opts = SparseModelOptions { max_points: cli.sparse_max_points };
    sparse_opts.validate()?;
    if cli.sparse_max_points.is_some() && cli.sparse_out.is_none() {
        bail!("--sparse-max-points limits the --sparse-out model; give --sparse-out DIR too");
    }

    let scene =
        open_scene(&scene_path, cli.engine.numdepth, cli.engine.bbox_margin, cli.engine.masks.as_deref())?;
    if let Some(limit) = cdsmvs::limits::memory_limit() {
        cdsmvs::engine::check_memory(&options, &scene, limit)?;
    }
    let refs = parse_refs(cli.engine.refs.as_deref(), &scene)?;
    let (models_dir, models) = open_models(&cli.engine)?;
    crate::models::weights_notice(&scene_path, &scene, &models, cli.common.quiet);
    let engines = devices
        .iter()
        .map(|&device| Engine::new(models.clone(), EngineOptions { device, ..options.clone() }))
        .collect::<cdsmvs::Result<Vec<Engine>>>()?;
    let stems = file_stems(&scene);
    // No output may replace an input (an image, a cam file, a model file) or another output.
    let mut inputs = Inputs::of_scene(&scene);
    inputs.extend([&models_dir]);
    let mut outputs = vec![Output::file("--out", &cli.out)];
    if let Some(dir) = &cli.depth_dir {
        let files = refs.iter().flat_map(|&r| depth_output_paths(dir, &stems[r]));
        outputs.push(Output::files("--depth-dir", dir, files));
    }
    outputs.extend(cli.colmap_workspace.as_ref().map(|d| Output::tree("--colmap-workspace", d)));
    outputs.extend(cli.sparse_out.as_ref().map(|d| Output::tree("--sparse-out", d)));
    outputs.extend(cli.report.as_ref().map(|r| Output::file("--report", r)));
    check_outputs(&outputs, &inputs)?;
    if let Some(ws) = &cli.colmap_workspace {
        // The workspace's files named after the views: none twice, letter case aside.
        let names = colmap_sparse::image_names(&scene, &refs);
        let files = cdsmvs::io::colmap_workspace::workspace_view_files(ws, &names);
        check_outputs(&[Output::files("--colmap-workspace", ws, files)], &inputs)?;
    }
    crate::report::check_path(cli.report.as_deref(), &inputs)?;
    let mut report = cli.report.as_ref().map(|_| {
        let mut r = cdsmvs::report::RunReport::new(crate::report::command_line());
        r.scene = crate::report::scene_rows(&scene_path, &scene);
        r.options = crate::report::engine_rows(&cli.engine);
        r.options.extend(crate::report::fusion_rows(&cli.fusion));
        r.models = crate::report::model_rows(&models_dir, &models);
        r
    });

    let t0 = Instant::now();
    let bar = progress_bar(refs.len(), cli.common.quiet, "depth maps");
    let mut views: Vec<FusionView> = Vec::with_capacity(refs.len());
    // The scene view of each fused view (views without sources are skipped).
    let mut fused_refs: Vec<usize> = Vec::with_capacity(refs.len());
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
        views.push(fusion_view_masked(&scene, &problem, &est, &mask)?);
        if let Some(r) = report.as_mut() {
            crate::report::add_estimate(r, &name, &est)?;
        }
        fused_refs.push(r);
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
    // Tracks (which views confirmed each point) only where an output needs them; the points are the same.
    let cloud = if cli.colmap_workspace.is_some() || cli.sparse_out.is_some() {
        fuse_with_tracks(&views, None, &method)?
    } else {
        fuse(&views, None, &method)?
    };
    cdsmvs::pipeline::check_cloud_not_empty(&cloud.summary)?;
    let t_write = Instant::now();
    write_ply(&cli.out, &cloud, ply_format(&cli.fusion))?;
    if let Some(ws) = &cli.colmap_workspace {
        let image_names = Some(colmap_sparse::image_names(&scene, &fused_refs));
        let opts = ColmapWorkspaceOptions { prob_thresholds, image_names, ..Default::default() };
        write_colmap_workspace(ws, &views, &opts)?;
        write_fused_with_visibility(ws, &cloud, views.len(), ply_format(&cli.fusion))?;
    }
    if let Some(dir) = &cli.sparse_out {
        let images = colmap_sparse::sparse_images(&scene, &fused_refs, &views);
        let model = colmap_sparse::write_sparse_model(dir, &images, &cloud, &sparse_opts)?;
        tracing::info!(
            points = model.num_points,
            bytes = model.bytes,
            "sparse model written to {}",
            dir.display()
        );
    }
    if let (Some(path), Some(mut r)) = (&cli.report, report) {
        r.parts = vec![
            ("depth maps".into(), depth_secs),
            ("fusion".into(), cloud.summary.elapsed.as_secs_f64()),
            ("writing the outputs".into(), t_write.elapsed().as_secs_f64()),
        ];
        r.count_agreeing(cloud.origins.iter().map(|o| o.num_consistent));
        crate::report::finish(r, &cloud.summary, &cli.out, path)?;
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
