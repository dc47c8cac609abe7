//! `fuse --part K/N` (one part of the cloud, resumable) and `fuse --merge N` (the parts into one
//! PLY), over a depth store; see docs/large-scenes.md.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use cdsmvs::fusion::parts::{fuse_part, PartEvent, PartIndex, PartPlan};
use cdsmvs::fusion::{FusionMethod, GipumaOptions};
use cdsmvs::io::colmap_sparse::{self, SparseModelOptions};
use cdsmvs::pipeline::DepthMask;
use cdsmvs::scene::Scene;
use cdsmvs::store::parts::{
    merge_parts, part_key, sha256_of_file, PartRecord, PartWriter, PlySink, PART_FORMAT,
};
use cdsmvs::store::parts_outputs::{SparseSink, VisSink};
use cdsmvs::store::{DepthStore, StoredViews};

use crate::args::ply_format;
use crate::fuse::FuseCmd;

/// What a part's points depend on, hashed into its key.
#[derive(serde::Serialize)]
struct KeyInputs<'a> {
    format: u32,
    count: usize,
    method: &'a FusionMethod,
    mask: String,
    names: &'a [String],
    outputs: &'a [cdsmvs::store::ViewOutputs],
    others: &'a [Vec<usize>],
    plan: &'a PartPlan,
}

pub(crate) struct PartSetup<'a> {
    pub(crate) store: &'a DepthStore,
    pub(crate) scene: &'a Scene,
    pub(crate) stored: &'a StoredViews<'a>,
    pub(crate) method: &'a FusionMethod,
    pub(crate) mask: DepthMask,
    pub(crate) max_memory: usize,
    pub(crate) prob_thresholds: &'a [f32],
}

fn gipuma<'a>(cmd: &FuseCmd, method: &'a FusionMethod) -> Result<&'a GipumaOptions> {
    if cmd.all_views {
        bail!(
            "--part/--merge fuse with --neighbours K (each view against its K best); leave out --all-views"
        );
    }
    if cmd.report.is_some() {
        bail!("--report is not written from parts yet; fuse without --part/--merge for a report");
    }
    match method {
        FusionMethod::Gipuma(o) => Ok(o),
        FusionMethod::Consistency(_) => {
            bail!("--part/--merge fuse with --fusion gipuma (consistency fusion has no streamed form)")
        }
    }
}

/// The plan and key of a cloud in `count` parts.
fn plan_and_key(
    cmd: &FuseCmd,
    s: &PartSetup<'_>,
    count: usize,
) -> Result<(PartPlan, Vec<Vec<usize>>, String)> {
    let others = s.stored.neighbours(s.scene, Some(cmd.neighbours));
    let footprints = s.stored.footprints()?;
    let plan = PartPlan::new(&footprints, count)?;
    let key = part_key(&KeyInputs {
        format: PART_FORMAT,
        count,
        method: s.method,
        mask: format!("{:?}", s.mask),
        names: &s.stored.names,
        outputs: &s.stored.outputs,
        others: &others,
        plan: &plan,
    })?;
    Ok((plan, others, key))
}

fn absolute(p: &Path) -> Result<PathBuf> {
    std::path::absolute(p).with_context(|| format!("{}: cannot make the path absolute", p.display()))
}

/// `fuse --part K/N`.
pub(crate) fn run_part(cmd: &FuseCmd, part: &str, s: &PartSetup<'_>) -> Result<()> {
    let part: PartIndex = part.parse()?;
    let opts = gipuma(cmd, s.method)?;
    for (name, given) in [
        ("--sparse-out", cmd.sparse_out.is_some()),
        ("--sparse-max-points", cmd.sparse_max_points.is_some()),
        ("--colmap-workspace", cmd.colmap_workspace.is_some()),
    ] {
        if given {
            bail!(
                "{name} is written by the merge from the parts' tracks: give it to `fuse --merge N`, not to --part"
            );
        }
    }
    let t0 = Instant::now();
    let (plan, others, key) = plan_and_key(cmd, s, part.count)?;
    let out = absolute(&cmd.out)?;
    let file = s.store.part_file_name(&out)?;
    if let Ok(rec) = s.store.part_status(part.index, part.count, &key) {
        if rec.file == file {
            if !cmd.common.quiet {
                eprintln!(
                    "part {}/{}: already fused ({} points in {}, record matches); skipped",
                    part.index, part.count, rec.points, rec.file
                );
            }
            return Ok(());
        }
    }
    let footprints = s.stored.footprints()?;
    let cameras = s.stored.cameras();
    let mut writer = PartWriter::create(&out)?;
    let mut failed: Option<cdsmvs::Error> = None;
    let report = fuse_part(s.stored, &cameras, &footprints, &others, opts, s.max_memory, &plan, part, |e| {
        let r = match e {
            PartEvent::Points(p) => writer.write(&p),
            PartEvent::Restart { .. } => writer.clear(),
        };
        if let Err(e) = &r {
            failed = Some(cdsmvs::Error::Fusion(e.to_string()));
        }
        r
    });
    let report = match (report, failed) {
        (Ok(r), _) => r,
        (Err(_), Some(e)) | (Err(e), None) => return Err(e.into()),
    };
    let points = writer.finish()?;
    let sha256 = sha256_of_file(&out).with_context(|| format!("{}: cannot read it back", out.display()))?;
    s.store.write_part_record(&PartRecord {
        format: PART_FORMAT,
        index: part.index,
        count: part.count,
        key,
        plan,
        file,
        sha256,
        points,
        margin: report.margin,
        attempts: report.attempts,
        reference_views: report.reference_views,
    })?;
    tracing::info!(
        loads = report.stats.loads,
        peak_cache_mb = report.stats.peak_cache_bytes >> 20,
        peak_mark_mb = report.stats.peak_mark_bytes >> 20,
        margin = report.margin,
        attempts = report.attempts,
        "part fused"
    );
    if !cmd.common.quiet {
        eprintln!(
            "part {}/{}: {points} points from {} of {} views (margin {:.4}, {} attempt(s)) in {:.1} s, written to {}",
            part.index,
            part.count,
            report.reference_views,
            s.stored.names.len(),
            report.margin,
            report.attempts,
            t0.elapsed().as_secs_f64(),
            out.display()
        );
    }
    Ok(())
}

/// `fuse --merge N`.
pub(crate) fn run_merge(cmd: &FuseCmd, count: usize, s: &PartSetup<'_>) -> Result<()> {
    gipuma(cmd, s.method)?;
    if count == 0 {
        bail!("--merge 0: give the N of the parts' --part K/N");
    }
    let t0 = Instant::now();
    let (_, _, key) = plan_and_key(cmd, s, count)?;
    let mut files = Vec::with_capacity(count);
    let mut total = 0usize;
    for k in 0..count {
        match s.store.part_status(k, count, &key) {
            Ok(rec) => {
                total += rec.points;
                files.push(s.store.part_file(&rec));
            }
            Err(why) => bail!(
                "{why}; run `cdsmvs-run fuse SCENE --work {} --part {k}/{count} --out PART.ply` with this merge's \
                 options (--neighbours and the fusion options), then merge again",
                s.store.root.display()
            ),
        }
    }
    let format = ply_format(&cmd.fusion);
    let mut ply = PlySink::create(&cmd.out, format)?;
    // The workspace's fused.ply and fused.ply.vis, and the sparse model, from the same stream.
    let mut ws = match &cmd.colmap_workspace {
        Some(dir) => {
            std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
            Some((
                PlySink::create(&dir.join("fused.ply"), format)?,
                VisSink::create(&dir.join("fused.ply.vis"), s.stored.names.len())?,
            ))
        }
        None => None,
    };
    let mut sparse = match &cmd.sparse_out {
        Some(dir) => {
            let images = colmap_sparse::sparse_images_of(s.scene, &s.stored.scene_index, s.stored.cameras());
            let opts = SparseModelOptions { max_points: cmd.sparse_max_points };
            Some(SparseSink::create(dir, images, &opts, total, s.max_memory)?)
        }
        None => None,
    };
    let points = merge_parts(&files, |h| {
        ply.push(h)?;
        if let Some((p, v)) = ws.as_mut() {
            p.push(h)?;
            v.push(h)?;
        }
        if let Some(m) = sparse.as_mut() {
            m.push(h)?;
        }
        Ok(())
    })?;
    if points != total {
        bail!("the parts hold {points} points, their records {total}; fuse the parts again");
    }
    ply.finish()?;
    if let (Some((p, v)), Some(dir)) = (ws, &cmd.colmap_workspace) {
        p.finish()?;
        v.finish()?;
        let pairs = s.stored.neighbours(s.scene, Some(cmd.neighbours));
        crate::fuse::write_workspace_views(dir, s.stored, s.scene, Some(pairs), s.prob_thresholds)?;
    }
    if let (Some(m), Some(dir)) = (sparse, &cmd.sparse_out) {
        let model = m.finish()?;
        tracing::info!(
            points = model.num_points,
            bytes = model.bytes,
            "sparse model written to {}",
            dir.display()
        );
    }
    if !cmd.common.quiet {
        eprintln!(
            "{count} parts merged in {:.1} s, {points} points written to {}",
            t0.elapsed().as_secs_f64(),
            cmd.out.display()
        );
    }
    Ok(())
}
