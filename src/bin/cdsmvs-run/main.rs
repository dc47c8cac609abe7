//! `cdsmvs-run SCENE --out fused.ply`: depth maps for every view of a scene, then one fused cloud;
//! `cdsmvs-run estimate` / `cdsmvs-run fuse`: the same in two resumable stages over a depth store.
//! One file per command ([`oneshot`], [`estimate`], [`fuse`]) over the shared arguments ([`args`]).

use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};

mod args;
mod estimate;
mod fuse;
mod models;
mod oneshot;
mod oom;
mod parts;
mod report;
mod signals;
mod view;

/// Out of memory is a named error, not an abort (see [`oom`]).
#[global_allocator]
static ALLOCATOR: oom::ExitOnOom = oom::ExitOnOom;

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
    run: oneshot::RunArgs,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Estimate depth maps into a depth store (resumes: views whose record matches are skipped).
    Estimate(estimate::EstimateCmd),
    /// Fuse the depth maps of a depth store into one cloud, in bounded memory.
    Fuse(fuse::FuseCmd),
    /// The paper's published weights: `models get NAME` fetches a set, `models list` shows them all.
    Models(models::ModelsCmd),
    /// Show a fused cloud, its cameras and each view's maps in the browser (or --export a static folder).
    View(view::ViewCmd),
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
    use tracing_subscriber::prelude::*;
    let fmt =
        tracing_subscriber::fmt::layer().with_writer(std::io::stderr).with_ansi(ansi).with_filter(filter);
    // Every warning is also kept for --report, whatever the filter shows.
    let warnings = report::WarningsLayer.with_filter(tracing_subscriber::filter::LevelFilter::WARN);
    let _ = tracing_subscriber::registry().with(fmt).with(warnings).try_init();
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        None => oneshot::run(cli.run),
        Some(Command::Estimate(cmd)) => estimate::run(cmd),
        Some(Command::Fuse(cmd)) => fuse::run(cmd),
        Some(Command::Models(cmd)) => models::run(cmd),
        Some(Command::View(cmd)) => view::run(cmd),
    }
}

fn main() -> ExitCode {
    // Before any other thread starts: they inherit the blocked signals.
    signals::install();
    let cli = Cli::parse();
    init_logging(match &cli.command {
        None => cli.run.common.verbose,
        Some(Command::Estimate(c)) => c.common.verbose,
        Some(Command::Fuse(c)) => c.common.verbose,
        Some(Command::Models(c)) => c.verbose(),
        Some(Command::View(c)) => c.common.verbose,
    });
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
