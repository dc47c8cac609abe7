//! `cdsmvs-run estimate SCENE --work DIR [--shard K/N]`: depth maps into a depth store, resuming
//! where a record matches.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Result};
use cdsmvs::engine::Engine;
use cdsmvs::io::outputs::{check_outputs, Inputs, Output};
use cdsmvs::pipeline::LoadOptions;
use cdsmvs::store::{estimate_views, DepthStore, EstimateSettings, Shard, ViewOutcome};
use clap::Args;

use crate::args::{
    engine_options, init_threads, open_models, open_scene, parse_refs, progress_bar, CommonArgs, EngineArgs,
};

#[derive(Debug, Args)]
pub(crate) struct EstimateCmd {
    /// Scene folder (as for the one-shot run).
    pub(crate) scene: PathBuf,
    /// The depth store folder (created when absent; shared by every shard).
    #[arg(long)]
    pub(crate) work: PathBuf,
    /// Only shard K of N (K from 0 to N-1): every N-th view of the run, starting at the K-th.
    #[arg(long)]
    pub(crate) shard: Option<String>,
    /// The store was made with other settings: take this run's and recompute every view.
    #[arg(long)]
    pub(crate) restart: bool,
    #[command(flatten)]
    pub(crate) engine: EngineArgs,
    #[command(flatten)]
    pub(crate) common: CommonArgs,
}

pub(crate) fn run(cmd: EstimateCmd) -> Result<()> {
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
    let scene =
        open_scene(&cmd.scene, cmd.engine.numdepth, cmd.engine.bbox_margin, cmd.engine.masks.as_deref())?;
    if let Some(limit) = cdsmvs::limits::memory_limit() {
        cdsmvs::engine::check_memory(&options, &scene, limit)?;
    }
    let refs = shard.select(&parse_refs(cmd.engine.refs.as_deref(), &scene)?);
    let (models_dir, models) = open_models(&cmd.engine)?;
    crate::models::weights_notice(&cmd.scene, &scene, &models, cmd.common.quiet);
    let settings = EstimateSettings::new(&options, &models_dir, cmd.engine.bbox_margin)?;
    // The store's own files must not be inputs (an image, a cam file, a model file).
    let mut inputs = Inputs::of_scene(&scene);
    inputs.extend([&models_dir]);
    let target = DepthStore { root: cmd.work.clone() };
    let mut own = target.own_files();
    own.extend(cdsmvs::store::file_stems(&scene).iter().flat_map(|s| target.view_files(s)));
    check_outputs(&[Output::files("--work", &cmd.work, own)], &inputs)?;
    // Open first: the ONNX Runtime build the record holds is the one loaded.
    let engine = Engine::new(models, options)?;
    let settings = settings.with_onnxruntime(cdsmvs::engine::onnxruntime_build());
    let store = DepthStore::create(&cmd.work, &settings, cmd.restart)?;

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
