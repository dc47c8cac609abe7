//! `cdsmvs-run fuse SCENE --work DIR --out fused.ply`: the depth maps of a store fused into one
//! cloud, streaming in bounded memory.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use cdsmvs::fusion::streaming::{fuse_gipuma_streaming, ViewSource};
use cdsmvs::fusion::{fuse, FusionMethod, FusionView};
use cdsmvs::io::ply::write_ply;
use cdsmvs::io::ply_stream::PlyStream;
use cdsmvs::store::{DepthStore, StoredViews};
use clap::Args;

use crate::args::{
    check_out, fusion_settings, init_threads, open_scene, parse_refs, ply_format, CommonArgs, FusionArgs,
};

#[derive(Debug, Args)]
pub(crate) struct FuseCmd {
    /// Scene folder the store was estimated from.
    pub(crate) scene: PathBuf,
    /// The depth store folder.
    #[arg(long)]
    pub(crate) work: PathBuf,
    /// Where to write the fused point cloud.
    #[arg(long, default_value = "fused.ply")]
    pub(crate) out: PathBuf,
    /// Check each view against its K best neighbours in the scene's view ranking.
    #[arg(long, default_value_t = DEFAULT_NEIGHBOURS)]
    pub(crate) neighbours: usize,
    /// Check each view against every other view (the one-shot run's fusion; all views in memory).
    #[arg(long)]
    pub(crate) all_views: bool,
    /// Memory for cached depth maps, e.g. 2G or 512M [default: a quarter of RAM, at most 2G].
    #[arg(long)]
    pub(crate) max_memory: Option<String>,
    /// Only these reference views (comma-separated view indices); default all.
    #[arg(long)]
    pub(crate) refs: Option<String>,
    #[command(flatten)]
    pub(crate) fusion: FusionArgs,
    #[command(flatten)]
    pub(crate) common: CommonArgs,
}

/// Default `fuse --neighbours` (measured on DTU scan24; see docs/large-scenes.md).
pub(crate) const DEFAULT_NEIGHBOURS: usize = 24;

pub(crate) fn run(cmd: FuseCmd) -> Result<()> {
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

/// `--max-memory`: `N`, `NK`, `NM` or `NG` bytes.
pub(crate) fn parse_bytes(text: &str) -> Result<usize> {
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
pub(crate) fn default_max_memory() -> usize {
    let total_kb = std::fs::read_to_string("/proc/meminfo").ok().and_then(|t| {
        t.lines().find(|l| l.starts_with("MemTotal:"))?.split_whitespace().nth(1)?.parse::<usize>().ok()
    });
    match total_kb {
        Some(kb) => (kb * 1024 / 4).min(2 << 30),
        None => 1 << 30,
    }
}
