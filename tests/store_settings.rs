//! The depth store's settings in `store.json`: a run detects that they were switched under it (a
//! concurrent `--restart`), and `--restart` recovers from an invalid `store.json` keeping the
//! views whose records still match.

mod common;

use std::path::PathBuf;

use cdsmvs::engine::{BackendKind, Engine, EngineOptions, Resolution};
use cdsmvs::io::models::ModelSet;
use cdsmvs::pipeline::LoadOptions;
use cdsmvs::scene::{Scene, SceneOptions};
use cdsmvs::store::{estimate_views, DepthStore, EstimateSettings, ViewOutcome};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn setup() -> (Engine, Scene, EstimateSettings) {
    let scene = Scene::open(root().join("examples/synthetic"), &SceneOptions::default()).expect("example");
    let models = ModelSet::open(root().join("models")).expect("bundled models");
    let opts = EngineOptions {
        resolution: Resolution::Exact(128, 128),
        views: 3,
        backend: BackendKind::Native,
        ort_library: common::ort_library(),
        ..EngineOptions::default()
    };
    let settings = EstimateSettings::new(&opts, &root().join("models"), 0.02).unwrap();
    (Engine::new(models, opts).expect("engine"), scene, settings)
}

/// A second run with `--restart` and other settings rewrites `store.json` while the first is
/// estimating: the first must not report success for a store whose settings are no longer its own.
#[test]
fn a_run_whose_store_settings_change_under_it_fails_naming_the_change() {
    let (engine, scene, settings) = setup();
    let tmp = tempfile::tempdir().unwrap();
    let work = tmp.path().join("w");
    let store = DepthStore::create(&work, &settings, false).unwrap();
    let other = EstimateSettings { numdepth: 96, ..settings.clone() };
    let mut switched = false;
    let refs: Vec<usize> = (0..scene.views.len()).collect();
    let result = estimate_views(&engine, &scene, &store, &settings, &refs, LoadOptions::default(), |_, o| {
        if !switched && matches!(o, ViewOutcome::Estimated { .. }) {
            // What `estimate --restart --numdepth 96` does first, from another process.
            DepthStore::create(&work, &other, true).unwrap();
            switched = true;
        }
    });
    let e = result.expect_err("the settings changed under the run").to_string();
    assert!(e.contains("changed while this run was estimating") && e.contains("numdepth"), "{e}");
    assert!(e.contains("--restart"), "{e}");

    // Switched after the last view was written: still caught, by the final check.
    let work2 = tmp.path().join("w2");
    let store2 = DepthStore::create(&work2, &settings, false).unwrap();
    let mut seen = 0;
    let result =
        estimate_views(&engine, &scene, &store2, &settings, &refs, LoadOptions::default(), |_, _| {
            seen += 1;
            if seen == refs.len() {
                DepthStore::create(&work2, &other, true).unwrap();
            }
        });
    assert!(result.is_err(), "a switch after the last view is caught too");
}

/// An invalid `store.json` is refused with advice that keeps the depth maps (not "remove the
/// folder"), and `--restart` rewrites it: every view whose record matches is skipped.
#[test]
fn restart_recovers_from_an_invalid_store_json_keeping_the_views() {
    let (engine, scene, settings) = setup();
    let tmp = tempfile::tempdir().unwrap();
    let work = tmp.path().join("w");
    let store = DepthStore::create(&work, &settings, false).unwrap();
    let refs: Vec<usize> = (0..scene.views.len()).collect();
    let first =
        estimate_views(&engine, &scene, &store, &settings, &refs, LoadOptions::default(), |_, _| {}).unwrap();
    assert_eq!(first.estimated, refs.len());
    let depth_before = std::fs::read(work.join("depth/00000002.pfm")).unwrap();

    let bads: [&[u8]; 4] = [b"{\"format\": 1, \"settings\": ", b"", b"\xff\xfe garbage", b"[]"];
    for bad in bads {
        std::fs::write(work.join("store.json"), bad).unwrap();
        let e = DepthStore::create(&work, &settings, false).unwrap_err().to_string();
        assert!(e.contains("store.json") && e.contains("--restart"), "{e}");
        assert!(!e.contains("remove the folder"), "advice must keep the depth maps: {e}");
        let e = DepthStore::open(&work).unwrap_err().to_string();
        assert!(e.contains("--restart") && !e.contains("remove the folder"), "{e}");

        let store = DepthStore::create(&work, &settings, true).expect("--restart rewrites store.json");
        let again =
            estimate_views(&engine, &scene, &store, &settings, &refs, LoadOptions::default(), |_, _| {})
                .unwrap();
        assert_eq!(again.skipped, refs.len(), "every view kept: {again:?}");
        assert_eq!(DepthStore::open(&work).unwrap().1, settings);
    }
    assert_eq!(std::fs::read(work.join("depth/00000002.pfm")).unwrap(), depth_before);
}
