//! `cdsmvs-run fuse SCENE --work DIR --out fused.ply`: the depth maps of a store fused into one
//! cloud, streaming in bounded memory.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use cdsmvs::fusion::streaming::{fuse_gipuma_streaming, fuse_gipuma_streaming_with_tracks, ViewSource};
use cdsmvs::fusion::{fuse, fuse_with_tracks, FusedCloud, FusionMethod, FusionView, Tracks};
use cdsmvs::io::colmap_sparse::{self, SparseModelOptions};
use cdsmvs::io::colmap_workspace::{
    write_colmap_workspace, write_fused_with_visibility, ColmapWorkspaceOptions,
};
use cdsmvs::io::outputs::{check_outputs, Inputs, Output};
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
    /// The mask folder the views were estimated with (`estimate --masks`) [default: masks/ beside
    /// images/ when it exists]; a view whose mask differs from its record is an error.
    #[arg(long)]
    pub(crate) masks: Option<PathBuf>,
    /// Also write the fused cloud as a COLMAP sparse model here (cameras.bin, images.bin,
    /// points3D.bin with tracks, points3D.ply with normals); the points are kept in memory.
    #[arg(long)]
    pub(crate) sparse_out: Option<PathBuf>,
    /// At most this many points in --sparse-out (evenly thinned, deterministic) [default: all].
    #[arg(long)]
    pub(crate) sparse_max_points: Option<usize>,
    /// Also write a COLMAP dense workspace here (images, sparse model, depth and normal maps,
    /// fused.ply with fused.ply.vis for COLMAP's meshers), as the one-shot run's; its depth and
    /// normal maps need every view in memory at once.
    #[arg(long)]
    pub(crate) colmap_workspace: Option<PathBuf>,
    /// Fuse only part K of N (K from 0, as --shard): the points whose reference back-projection
    /// lies in slab K of the scene; `--merge N` joins the N parts into the cloud one fuse writes.
    #[arg(long, value_name = "K/N", conflicts_with = "merge")]
    pub(crate) part: Option<String>,
    /// Merge the N parts fused with --part K/N (same options) into --out.
    #[arg(long, value_name = "N")]
    pub(crate) merge: Option<usize>,
    /// Also write a self-contained HTML report of the fusion here (see the one-shot run's --report).
    #[arg(long)]
    pub(crate) report: Option<PathBuf>,
    #[command(flatten)]
    pub(crate) fusion: FusionArgs,
    #[command(flatten)]
    pub(crate) common: CommonArgs,
}

/// Default `fuse --neighbours` (measured on DTU scan24; see docs/large-scenes.md).
pub(crate) const DEFAULT_NEIGHBOURS: usize = 24;

pub(crate) fn run(cmd: FuseCmd) -> Result<()> {
    // The store's estimates have the cascade's three stages.
    let (method, prob_thresholds, mask) = fusion_settings(&cmd.fusion, 3)?;
    if cmd.neighbours == 0 && !cmd.all_views {
        bail!("--neighbours 0: each view needs at least one neighbour to be checked against (default {DEFAULT_NEIGHBOURS})");
    }
    let max_memory = match &cmd.max_memory {
        Some(t) => parse_bytes(t)?,
        None => default_max_memory(),
    };
    let sparse_opts = SparseModelOptions { max_points: cmd.sparse_max_points };
    sparse_opts.validate()?;
    if cmd.sparse_max_points.is_some() && cmd.sparse_out.is_none() {
        bail!("--sparse-max-points limits the --sparse-out model; give --sparse-out DIR too");
    }
    init_threads(cmd.common.threads)?;
    check_out(&cmd.out)?;
    if let Some(dir) = &cmd.sparse_out {
        cdsmvs::io::outputs::check_output_dir("--sparse-out", dir)?;
    }
    if let Some(dir) = &cmd.colmap_workspace {
        cdsmvs::io::outputs::check_output_dir("--colmap-workspace", dir)?;
    }
    // Views come and go from the cache: hand their buffers back to the system when freed, so the
    // process's memory stays that of the cache (glibc would otherwise keep them in its heaps).
    cdsmvs::onnx::runtime::release_large_frees(1 << 20);
    let (store, settings) = DepthStore::open(&cmd.work)?;
    let scene = open_scene(&cmd.scene, settings.numdepth, settings.bbox_margin, cmd.masks.as_deref())?;
    let refs = parse_refs(cmd.refs.as_deref(), &scene)?;
    // The cloud must not replace an input image or cam file, or a file of the store.
    let mut inputs = Inputs::of_scene(&scene);
    inputs.extend(store.own_files());
    let mut outputs = vec![Output::file("--out", &cmd.out)];
    outputs.extend(cmd.sparse_out.as_ref().map(|d| Output::tree("--sparse-out", d)));
    outputs.extend(cmd.colmap_workspace.as_ref().map(|d| Output::tree("--colmap-workspace", d)));
    outputs.extend(cmd.report.as_ref().map(|r| Output::file("--report", r)));
    check_outputs(&outputs, &inputs)?;
    crate::report::check_path(cmd.report.as_deref(), &inputs)?;
    let mut report = cmd.report.as_ref().map(|_| crate::report::fuse_report(&cmd, &scene, &settings));
    let tracks = cmd.sparse_out.is_some() || cmd.colmap_workspace.is_some();
    let stored = StoredViews::open(&store, &settings, &scene, &refs, mask)?;
    if cmd.part.is_some() || cmd.merge.is_some() {
        let setup = crate::parts::PartSetup {
            store: &store,
            scene: &scene,
            stored: &stored,
            method: &method,
            mask,
            max_memory,
            prob_thresholds: &prob_thresholds,
        };
        return match (&cmd.part, cmd.merge) {
            (Some(p), _) => crate::parts::run_part(&cmd, p, &setup),
            (None, Some(n)) => crate::parts::run_merge(&cmd, n, &setup),
            (None, None) => Ok(()),
        };
    }
    let t0 = Instant::now();
    let format = ply_format(&cmd.fusion);
    let neighbours = (!cmd.all_views).then_some(cmd.neighbours);
    // With --sparse-out or --colmap-workspace the points and their tracks are also gathered (the
    // depth maps still stream).
    let kept: Option<FusedCloud>;
    let (points, summary) = match (&method, neighbours) {
        (FusionMethod::Gipuma(opts), Some(_)) => {
            let others = stored.neighbours(&scene, neighbours);
            let mut ply = PlyStream::create(&cmd.out, format)?;
            let mut gathered = tracks.then(empty_cloud);
            let sink = |p: cdsmvs::fusion::streaming::PointsOut<'_>| {
                if let Some(c) = gathered.as_mut() {
                    gather(c, &p);
                }
                if let Some(r) = report.as_mut() {
                    r.count_agreeing(p.track_lens.iter().map(|&l| l.saturating_sub(1)));
                }
                ply.write(p.points, p.normals, p.colors)
            };
            // The report counts the agreeing views of each point from the tracks' lengths.
            let (summary, stats) = if tracks || cmd.report.is_some() {
                fuse_gipuma_streaming_with_tracks(&stored, &others, opts, max_memory, sink)?
            } else {
                fuse_gipuma_streaming(&stored, &others, opts, max_memory, sink)?
            };
            kept = gathered;
            tracing::info!(
                loads = stats.loads,
                peak_cache_mb = stats.peak_cache_bytes >> 20,
                peak_mark_mb = stats.peak_mark_bytes >> 20,
                "streaming fusion"
            );
            cdsmvs::pipeline::check_cloud_not_empty(&summary)?;
            (ply.finish()?, summary)
        }
        _ => {
            // All views in memory: the one-shot run's fusion (and consistency fusion, which has no
            // streaming form yet).
            let views: Vec<FusionView> =
                (0..stored.len()).map(|i| stored.load(i)).collect::<cdsmvs::Result<_>>()?;
            let pairs = neighbours.map(|_| stored.neighbours(&scene, neighbours));
            let cloud = if tracks {
                fuse_with_tracks(&views, pairs.as_deref(), &method)?
            } else {
                fuse(&views, pairs.as_deref(), &method)?
            };
            cdsmvs::pipeline::check_cloud_not_empty(&cloud.summary)?;
            write_ply(&cmd.out, &cloud, format)?;
            if let Some(r) = report.as_mut() {
                r.count_agreeing(cloud.origins.iter().map(|o| o.num_consistent));
            }
            let out = (cloud.len(), cloud.summary.clone());
            kept = tracks.then_some(cloud);
            out
        }
    };
    if let (Some(ws), Some(cloud)) = (&cmd.colmap_workspace, &kept) {
        write_workspace_views(
            ws,
            &stored,
            &scene,
            neighbours.map(|_| stored.neighbours(&scene, neighbours)),
            &prob_thresholds,
        )?;
        write_fused_with_visibility(ws, cloud, stored.len(), format)?;
    }
    if let (Some(dir), Some(cloud)) = (&cmd.sparse_out, &kept) {
        let cameras = stored.outputs.iter().map(|o| o.camera.camera());
        let images = colmap_sparse::sparse_images_of(&scene, &stored.scene_index, cameras);
        let model = colmap_sparse::write_sparse_model(dir, &images, cloud, &sparse_opts)?;
        tracing::info!(
            points = model.num_points,
            bytes = model.bytes,
            "sparse model written to {}",
            dir.display()
        );
    }
    if let (Some(path), Some(r)) = (&cmd.report, report) {
        crate::report::finish_fuse(r, &stored, &summary, t0.elapsed().as_secs_f64(), &cmd.out, path)?;
    }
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

/// The views' part of a COLMAP workspace (`--colmap-workspace`: images, sparse model, depth and
/// normal maps, the .cfg files; not fused.ply), every stored view loaded; `pairs`: each view's
/// source views for patch-match.cfg (the fusion's neighbour lists; `None`: all other views).
pub(crate) fn write_workspace_views(
    ws: &std::path::Path,
    stored: &StoredViews<'_>,
    scene: &cdsmvs::scene::Scene,
    pairs: Option<Vec<Vec<usize>>>,
    prob_thresholds: &[f32],
) -> Result<()> {
    let views: Vec<FusionView> = (0..stored.len()).map(|i| stored.load(i)).collect::<cdsmvs::Result<_>>()?;
    let image_names = Some(colmap_sparse::image_names(scene, &stored.scene_index));
    let opts = ColmapWorkspaceOptions {
        prob_thresholds: prob_thresholds.to_vec(),
        pairs,
        image_names,
        ..Default::default()
    };
    write_colmap_workspace(ws, &views, &opts)?;
    Ok(())
}

fn empty_cloud() -> FusedCloud {
    FusedCloud {
        points: Vec::new(),
        normals: Vec::new(),
        colors: Vec::new(),
        origins: Vec::new(),
        tracks: Some(Tracks::default()),
        per_view_kept: Vec::new(),
        summary: cdsmvs::fusion::FusionSummary {
            method: "gipuma",
            num_points: 0,
            views: Vec::new(),
            elapsed: std::time::Duration::ZERO,
        },
    }
}

/// Appends a tile of streamed points and their tracks to `cloud`.
fn gather(cloud: &mut FusedCloud, p: &cdsmvs::fusion::streaming::PointsOut<'_>) {
    cloud.points.extend_from_slice(p.points);
    cloud.normals.extend_from_slice(p.normals);
    cloud.colors.extend_from_slice(p.colors);
    if let Some(t) = cloud.tracks.as_mut() {
        t.elements.extend_from_slice(p.track_elements);
        for &len in p.track_lens {
            let last = *t.offsets.last().unwrap_or(&0);
            t.offsets.push(last + len as usize);
        }
    }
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
