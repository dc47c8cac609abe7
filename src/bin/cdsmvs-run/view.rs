//! `cdsmvs-run view PLY [--scene SCENE] [--depth-dir DIR | --work STORE]`: the cloud, its cameras
//! and each view's maps in the browser, served on 127.0.0.1 until Ctrl-C; `--export DIR` writes
//! the same viewer as a static folder instead.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use cdsmvs::io::outputs::{check_dir_not_input, check_output_dir, Inputs};
use cdsmvs::view::server::ViewerServer;
use cdsmvs::view::{DepthSource, LodOrigin, Viewer};
use clap::Args;

use crate::args::{init_threads, open_scene, CommonArgs};

#[derive(Debug, Args)]
pub(crate) struct ViewCmd {
    /// The fused cloud (PLY) to show.
    pub(crate) ply: PathBuf,
    /// The scene the cloud was made from: its cameras, photographs and masks.
    #[arg(long)]
    pub(crate) scene: Option<PathBuf>,
    /// A one-shot run's --depth-dir (with --scene): each view's depth and stage confidences.
    #[arg(long, conflicts_with = "work")]
    pub(crate) depth_dir: Option<PathBuf>,
    /// A depth store (`estimate --work`): the cameras, depth and confidences of its views.
    #[arg(long)]
    pub(crate) work: Option<PathBuf>,
    /// The scene's mask folder [default: masks/ beside images/ when it exists].
    #[arg(long)]
    pub(crate) masks: Option<PathBuf>,
    /// Port to listen on (0: any free port).
    #[arg(long, default_value_t = 8000)]
    pub(crate) port: u16,
    /// Address to listen on; any other than a loopback address shows the cloud and the
    /// photographs to every machine that can reach this one.
    #[arg(long, default_value_t = IpAddr::V4(Ipv4Addr::LOCALHOST))]
    pub(crate) bind: IpAddr,
    /// Write the viewer as a static folder (index.html and data/) here instead of serving it.
    #[arg(long)]
    pub(crate) export: Option<PathBuf>,
    #[command(flatten)]
    pub(crate) common: CommonArgs,
}

pub(crate) fn run(cmd: ViewCmd) -> Result<()> {
    init_threads(cmd.common.threads)?;
    if !cmd.ply.is_file() {
        anyhow::bail!("{}: no such PLY file; name the fused cloud to show", cmd.ply.display());
    }
    if let Some(dir) = &cmd.export {
        check_output_dir("--export", dir)?;
    }
    let scene = cmd
        .scene
        .as_deref()
        .map(|s| open_scene(s, 192, 0.02, cmd.masks.as_deref()))
        .transpose()
        .context("opening --scene")?;
    let depth = match (&cmd.depth_dir, &cmd.work) {
        (Some(d), _) => DepthSource::DepthDir(d.clone()),
        (None, Some(w)) => DepthSource::Store(w.clone()),
        (None, None) => DepthSource::None,
    };
    if let Some(dir) = &cmd.export {
        // The export must not write over or into what it shows.
        let mut inputs = Inputs::new([cmd.ply.clone()]);
        inputs.extend(scene.iter().flat_map(|s| s.input_files()));
        inputs.extend(cmd.depth_dir.iter().chain(&cmd.work));
        check_dir_not_input("--export", dir, &inputs)?;
    }
    let viewer = Viewer::open(&cmd.ply, scene.as_ref(), &depth)?;
    if !cmd.common.quiet {
        let h = &viewer.lod.header;
        let how = match &viewer.origin {
            LodOrigin::Cached(p) => format!("read from {}", p.display()),
            LodOrigin::Built { seconds, cached: Ok(p) } => {
                format!("built in {seconds:.1} s, cached in {}", p.display())
            }
            LodOrigin::Built { seconds, cached: Err(_) } => format!("built in {seconds:.1} s, not cached"),
        };
        eprintln!(
            "{} points in {} levels ({how}); {} views{}",
            h.points,
            h.levels.len(),
            viewer.views.len(),
            if h.has_confidence { ", confidences from their depth maps" } else { "" }
        );
    }
    if let Some(dir) = &cmd.export {
        let s = cdsmvs::view::export::export(&viewer, dir)?;
        if !cmd.common.quiet {
            eprintln!(
                "viewer exported to {}: {} files, {:.1} MB; serve it with any static server, e.g. \
                 python3 -m http.server -d {}",
                dir.display(),
                s.files,
                s.bytes as f64 / 1e6,
                dir.display()
            );
        }
        return Ok(());
    }
    if !cmd.bind.is_loopback() {
        eprintln!(
            "warning: --bind {} serves the cloud, its cameras and photographs to every machine that can reach this one",
            cmd.bind
        );
    }
    let server = Arc::new(ViewerServer::bind(SocketAddr::new(cmd.bind, cmd.port))?);
    // The URL goes to stdout (scripts read it); Ctrl-C ends the process (signals.rs).
    println!("viewer: {} (Ctrl-C to stop)", server.url());
    use std::io::Write;
    let _ = std::io::stdout().flush();
    server.serve(Arc::new(viewer), 4);
    Ok(())
}
