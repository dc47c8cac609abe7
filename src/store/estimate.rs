//! The resumable, shardable estimate loop: every view of a run whose record does not match is
//! estimated and written to the store, under its lock.
//!
//! A view is skipped when its record matches this run (settings, image hashes, cameras) and its
//! files have their recorded hashes; anything else (no record: never estimated or killed before
//! the record was written; a record of other inputs; a missing or corrupt file) is recomputed. A
//! view locked by another process is put back and waited for at the end; when its lock comes free
//! its record is checked again, so a view finished elsewhere is not estimated twice.

use std::collections::HashMap;

use super::record::{EstimateSettings, InputHasher, ViewInputs};
use super::{lock, DepthStore, ViewStatus};
use crate::engine::{DepthProblem, Engine};
use crate::error::{Error, Result};
use crate::pipeline::{for_each_problem, LoadOptions};
use crate::scene::Scene;

/// What happened to one view.
#[derive(Debug, Clone, PartialEq)]
pub enum ViewOutcome {
    /// Its record matched: nothing to do.
    Skipped,
    /// Estimated (it had no record).
    Estimated { seconds: f64 },
    /// Estimated again: its record or files no longer fitted (the reason).
    Recomputed { seconds: f64, reason: String },
    /// Another process estimated it while this one waited for its lock.
    DoneElsewhere,
    /// Not estimated: it has no source views (recorded as such).
    NoSources,
}

/// Counts of a run of [`estimate_views`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EstimateReport {
    pub skipped: usize,
    pub estimated: usize,
    pub recomputed: usize,
    pub done_elsewhere: usize,
    pub no_sources: usize,
}

impl EstimateReport {
    fn count(&mut self, o: &ViewOutcome) {
        match o {
            ViewOutcome::Skipped => self.skipped += 1,
            ViewOutcome::Estimated { .. } => self.estimated += 1,
            ViewOutcome::Recomputed { .. } => self.recomputed += 1,
            ViewOutcome::DoneElsewhere => self.done_elsewhere += 1,
            ViewOutcome::NoSources => self.no_sources += 1,
        }
    }
}

struct Job {
    inputs: ViewInputs,
    /// Why the stored view does not do (`None`: there is none).
    reason: Option<String>,
}

/// Estimate the views `refs` of `scene` into `store` (opened with [`DepthStore::create`] and the
/// same `settings`), skipping those whose records match. `each` hears about every view as it is
/// decided (scene index and outcome).
pub fn estimate_views(
    engine: &Engine,
    scene: &Scene,
    store: &DepthStore,
    settings: &EstimateSettings,
    refs: &[usize],
    load: LoadOptions,
    mut each: impl FnMut(usize, &ViewOutcome),
) -> Result<EstimateReport> {
    let stems = super::file_stems(scene);
    let mut hasher = InputHasher::default();
    let mut report = EstimateReport::default();
    let mut jobs: HashMap<usize, Job> = HashMap::new();
    let mut todo = Vec::new();
    for &r in refs {
        let inputs = hasher.inputs(scene, r, settings.views)?;
        match store.status(&stems[r], settings, &inputs) {
            ViewStatus::Current(_) => {
                report.count(&ViewOutcome::Skipped);
                each(r, &ViewOutcome::Skipped);
                continue;
            }
            ViewStatus::Missing => jobs.insert(r, Job { inputs, reason: None }),
            ViewStatus::Stale(why) => {
                tracing::info!(view = %scene.views[r].name, "stale: {why}; recomputing");
                jobs.insert(r, Job { inputs, reason: Some(why) })
            }
        };
        todo.push(r);
    }

    // Estimate one view whose lock is held; `problem` is its loaded problem.
    let run = |r: usize, job: &Job, problem: Result<DepthProblem>| -> Result<ViewOutcome> {
        let stem = &stems[r];
        // Another process may have finished it since it was checked.
        if let ViewStatus::Current(_) = store.status(stem, settings, &job.inputs) {
            return Ok(ViewOutcome::DoneElsewhere);
        }
        store.clean_temporaries(stem);
        let problem = match problem {
            Ok(p) => p,
            Err(Error::Scene(msg)) if scene.pairs.get(r).is_none_or(|p| p.is_empty()) => {
                tracing::warn!("skipping view {}: {msg}", scene.views[r].name);
                store.check_settings(settings)?;
                store.write_skipped(stem, settings, &job.inputs, &msg)?;
                return Ok(ViewOutcome::NoSources);
            }
            Err(e) => return Err(e),
        };
        let engine_view: Vec<usize> = problem.view_indices.clone();
        let recorded: Vec<&str> = std::iter::once(&job.inputs.reference)
            .chain(&job.inputs.sources)
            .map(|i| i.view.as_str())
            .collect();
        let used: Vec<&str> = engine_view.iter().map(|&i| scene.views[i].name.as_str()).collect();
        if recorded != used {
            return Err(Error::Scene(format!(
                "view {}: the engine used views {used:?}, the record would say {recorded:?}",
                scene.views[r].name
            )));
        }
        let est = engine.estimate(&problem)?;
        // Under the view's lock: a concurrent --restart may have switched the store's settings.
        store.check_settings(settings)?;
        store.write_view(stem, settings, &job.inputs, &problem, &est)?;
        let seconds = est.timings.total;
        Ok(match &job.reason {
            None => ViewOutcome::Estimated { seconds },
            Some(reason) => ViewOutcome::Recomputed { seconds, reason: reason.clone() },
        })
    };

    let mut deferred = Vec::new();
    for_each_problem(engine, scene, &todo, load, |r, problem| {
        let Some(job) = jobs.get(&r) else { return Ok(()) };
        let Some(_lock) = lock::try_lock(&store.lock_path(&stems[r]))? else {
            tracing::info!(view = %scene.views[r].name, "another process holds this view; coming back to it");
            deferred.push(r);
            return Ok(());
        };
        let outcome = run(r, job, problem)?;
        report.count(&outcome);
        each(r, &outcome);
        Ok(())
    })?;
    for r in deferred {
        let Some(job) = jobs.get(&r) else { continue };
        let _lock = lock::lock(&store.lock_path(&stems[r]))?;
        let outcome = match store.status(&stems[r], settings, &job.inputs) {
            ViewStatus::Current(_) => ViewOutcome::DoneElsewhere,
            _ => run(r, job, engine.problem(scene, r))?,
        };
        report.count(&outcome);
        each(r, &outcome);
    }
    // Skipped views were checked against the settings read at the start: check they still hold.
    store.check_settings(settings)?;
    Ok(report)
}
