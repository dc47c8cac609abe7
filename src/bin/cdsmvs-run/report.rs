//! `--report FILE.html` of the one-shot run and of `fuse`: the tracing layer that collects every
//! warning of the run, the report's path checks, and what the commands' arguments add to the
//! report ([`cdsmvs::report::RunReport`]).

use std::fmt::Debug;
use std::path::Path;
use std::sync::Mutex;

use anyhow::Result;
use cdsmvs::engine::DepthEstimate;
use cdsmvs::fusion::streaming::ViewSource;
use cdsmvs::io::outputs::{check_not_input, check_output_file, Inputs};
use cdsmvs::report::RunReport;
use cdsmvs::scene::Scene;
use tracing::field::{Field, Visit};
use tracing_subscriber::layer::{Context, Layer};

use crate::args::{EngineArgs, FusionArgs};
use crate::fuse::FuseCmd;

static WARNINGS: Mutex<Vec<String>> = Mutex::new(Vec::new());

/// Collects the message (and fields) of every warning and error event, whatever the log filter.
pub(crate) struct WarningsLayer;

struct Message(String);

impl Visit for Message {
    fn record_debug(&mut self, field: &Field, value: &dyn Debug) {
        if field.name() == "message" {
            self.0.insert_str(0, &format!("{value:?}"));
        } else {
            self.0.push_str(&format!(" {}={value:?}", field.name()));
        }
    }
    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            self.0.insert_str(0, value);
        } else {
            self.0.push_str(&format!(" {}={value}", field.name()));
        }
    }
}

impl<S: tracing::Subscriber> Layer<S> for WarningsLayer {
    fn on_event(&self, event: &tracing::Event<'_>, _ctx: Context<'_, S>) {
        // Levels compare by verbosity: WARN and ERROR are the least verbose.
        if *event.metadata().level() > tracing::Level::WARN {
            return;
        }
        let mut m = Message(String::new());
        event.record(&mut m);
        if let Ok(mut w) = WARNINGS.lock() {
            w.push(format!("{}: {}", event.metadata().level(), m.0.trim()));
        }
    }
}

/// The warnings collected so far.
pub(crate) fn warnings() -> Vec<String> {
    WARNINGS.lock().map(|w| w.clone()).unwrap_or_default()
}

/// Checks `--report` as an output (before any work): a file that can be written and is no input.
pub(crate) fn check_path(report: Option<&Path>, inputs: &Inputs) -> Result<()> {
    if let Some(p) = report {
        check_output_file("--report", p)?;
        check_not_input("--report", p, inputs)?;
    }
    Ok(())
}

/// The command line as run.
pub(crate) fn command_line() -> String {
    std::env::args().collect::<Vec<_>>().join(" ")
}

pub(crate) fn scene_rows(path: &Path, scene: &Scene) -> Vec<(String, String)> {
    let first = scene.views.first().map(|v| format!("{}x{}", v.width, v.height)).unwrap_or_default();
    vec![
        ("folder".into(), path.display().to_string()),
        ("views".into(), scene.views.len().to_string()),
        ("first image size".into(), first),
        ("masks".into(), scene.views.iter().filter(|v| v.mask.is_some()).count().to_string()),
    ]
}

pub(crate) fn engine_rows(e: &EngineArgs) -> Vec<(String, String)> {
    let size = e
        .size
        .clone()
        .unwrap_or_else(|| format!("max {}{}", e.max_size, if e.pad { ", padded" } else { "" }));
    vec![
        ("--size / --max-size".into(), size),
        ("--views".into(), e.views.to_string()),
        ("--numdepth".into(), e.numdepth.to_string()),
        ("--ndepths".into(), e.ndepths.clone()),
        ("--ratios".into(), e.ratios.clone()),
        ("--interval-scale".into(), e.interval_scale.to_string()),
        ("--backend".into(), format!("{:?}", e.backend)),
        ("--precision".into(), format!("{:?}", e.precision)),
        ("--device".into(), e.device.clone()),
        ("--refs".into(), e.refs.clone().unwrap_or_else(|| "all".into())),
    ]
}

pub(crate) fn fusion_rows(f: &FusionArgs) -> Vec<(String, String)> {
    vec![
        ("--fusion".into(), format!("{:?}", f.fusion).to_lowercase()),
        ("--prob-thresholds".into(), f.prob_thresholds.clone()),
        ("--disp-thresh".into(), f.disp_thresh.to_string()),
        ("--num-consistent".into(), f.num_consistent.to_string()),
        ("--range-end-mask".into(), f.range_end_mask.to_string()),
        ("--no-volume-crop".into(), f.no_volume_crop.to_string()),
    ]
}

pub(crate) fn model_rows(dir: &Path, models: &cdsmvs::io::models::ModelSet) -> Vec<(String, String)> {
    vec![
        ("folder".into(), dir.display().to_string()),
        ("checkpoint".into(), models.manifest.checkpoint.clone()),
        ("export version".into(), models.manifest.version.to_string()),
        ("temperature".into(), models.manifest.temperature.to_string()),
    ]
}

/// Adds an estimated view: thumbnails of its depth and last-stage confidence, its times.
pub(crate) fn add_estimate(r: &mut RunReport, name: &str, est: &DepthEstimate) -> cdsmvs::Result<()> {
    r.add_view(name, est.depth.view(), est.stages.last().map(|s| s.confidence.view()))?;
    if let Some(v) = r.views.last_mut() {
        let t = &est.timings;
        v.seconds = Some(t.total);
        v.parts = vec![
            ("features", t.features),
            ("warp", t.warp),
            ("visibility", t.visibility),
            ("regularisation", t.regularisation),
            ("refine", t.refine),
        ];
    }
    Ok(())
}

/// The fusion's numbers (points kept per view, in the order the views were added) and the
/// warnings, then the page, written atomically.
pub(crate) fn finish(
    mut r: RunReport,
    summary: &cdsmvs::fusion::FusionSummary,
    out: &Path,
    path: &Path,
) -> Result<()> {
    for (v, s) in r.views.iter_mut().zip(&summary.views) {
        v.points_kept = Some(s.kept);
    }
    r.points = summary.num_points;
    r.output = out.display().to_string();
    r.warnings = warnings();
    r.write(path)?;
    Ok(())
}

/// The report of a `fuse` run, before the fusion.
pub(crate) fn fuse_report(
    cmd: &FuseCmd,
    scene: &Scene,
    settings: &cdsmvs::store::EstimateSettings,
) -> RunReport {
    let mut r = RunReport::new(command_line());
    r.scene = scene_rows(&cmd.scene, scene);
    r.scene.push(("depth store".into(), cmd.work.display().to_string()));
    r.options = fusion_rows(&cmd.fusion);
    let k = if cmd.all_views { "all".into() } else { cmd.neighbours.to_string() };
    r.options.push(("--neighbours".into(), k));
    let s = settings;
    r.models = vec![
        ("models manifest sha256 (store)".into(), s.models_manifest_sha256.clone()),
        (
            "estimate settings (store)".into(),
            format!(
                "views {}, numdepth {}, ndepths {:?}, ratios {:?}, interval scale {}, {}",
                s.views, s.numdepth, s.ndepths, s.ratios, s.interval_scale, s.resolution
            ),
        ),
    ];
    r
}

/// A `fuse` report finished: each stored view read again for its thumbnails, then [`finish`].
pub(crate) fn finish_fuse(
    mut r: RunReport,
    stored: &cdsmvs::store::StoredViews<'_>,
    summary: &cdsmvs::fusion::FusionSummary,
    fuse_secs: f64,
    out: &Path,
    path: &Path,
) -> Result<()> {
    r.parts = vec![("fusion and writing the cloud".into(), fuse_secs)];
    let t = std::time::Instant::now();
    for i in 0..stored.len() {
        let v = stored.load(i)?;
        r.add_view(&v.name, v.depth.view(), v.confidence.last().map(|c| c.view()))?;
    }
    r.parts.push(("reading the views again for the report".into(), t.elapsed().as_secs_f64()));
    finish(r, summary, out, path)
}
