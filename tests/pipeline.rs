//! The view loader: cached and prefetched problems equal freshly loaded ones.

mod common;

use std::path::PathBuf;

use cdsmvs::engine::{Engine, EngineOptions, ImageCache, Resolution};
use cdsmvs::io::models::ModelSet;
use cdsmvs::pipeline::{for_each_problem, LoadOptions};
use cdsmvs::scene::{Scene, SceneOptions};

fn setup() -> (Engine, Scene) {
    setup_at(Resolution::MaxSize(320))
}

fn setup_at(resolution: Resolution) -> (Engine, Scene) {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let scene =
        Scene::open(root.join("examples/synthetic"), &SceneOptions::default()).expect("example scene");
    let models = ModelSet::open(root.join("models")).expect("bundled models");
    let opts = EngineOptions {
        resolution,
        views: 3,
        ort_library: common::ort_library(),
        ..EngineOptions::default()
    };
    (Engine::new(models, opts).expect("engine"), scene)
}

/// At 320x256 the cache keeps the resized inputs; at the images' own 640x512 (and padded) it
/// keeps the decoded bytes and resizes them again: either way a problem equals a fresh load.
#[test]
fn cached_and_prefetched_problems_equal_fresh_ones() {
    let resolutions =
        [Resolution::MaxSize(320), Resolution::MaxSize(640), Resolution::Pad { max_size: None }];
    for resolution in resolutions {
        let (engine, scene) = setup_at(resolution);
        let refs: Vec<usize> = (0..scene.views.len()).chain([0, 2]).collect();
        let fresh: Vec<_> = refs.iter().map(|&r| engine.problem(&scene, r).expect("problem")).collect();
        for (prefetch, budget) in [(false, 64 << 20), (true, 64 << 20), (false, 1 << 20)] {
            let mut seen = Vec::new();
            let opts = LoadOptions { prefetch, cache_bytes: budget };
            for_each_problem(&engine, &scene, &refs, opts, |r, p| {
                seen.push((r, p?));
                Ok(())
            })
            .expect("run");
            assert_eq!(seen.len(), fresh.len());
            for ((r, p), f) in seen.iter().zip(&fresh) {
                let what = format!("view {r} at {resolution:?}, prefetch {prefetch}, budget {budget}");
                assert_eq!(*r, f.reference);
                assert_eq!(p.view_indices, f.view_indices);
                assert_eq!(p.images, f.images, "{what}: images differ");
                for (a, b) in p.cameras.iter().zip(&f.cameras) {
                    assert_eq!(a.k, b.k, "{what}: cameras differ");
                }
            }
        }
    }
}

#[test]
fn full_size_runs_cache_decoded_images() {
    let (engine, scene) = setup_at(Resolution::MaxSize(640));
    // A decoded 640x512 image is 983,040 bytes, a quarter of its float copy.
    let mut cache = ImageCache::new(2 * 983_040);
    for r in 0..scene.views.len() {
        engine.problem_cached(&scene, r, &mut cache).expect("problem");
        assert!(cache.bytes() <= 2 * 983_040, "cache holds {} bytes", cache.bytes());
    }
    assert_eq!(cache.bytes(), 2 * 983_040);
}

#[test]
fn cache_respects_its_budget_and_an_error_stops_the_run() {
    let (engine, scene) = setup();
    // 320x256 RGB f32 is 983,040 bytes: a budget of two images keeps at most two.
    let mut cache = ImageCache::new(2 * 983_040);
    for r in 0..scene.views.len() {
        engine.problem_cached(&scene, r, &mut cache).expect("problem");
        assert!(cache.bytes() <= 2 * 983_040, "cache holds {} bytes", cache.bytes());
    }
    assert!(cache.bytes() > 0);
    let mut calls = 0;
    let refs = [0, 1, 2, 3];
    let err = for_each_problem(&engine, &scene, &refs, LoadOptions::default(), |_, _| {
        calls += 1;
        Err(cdsmvs::Error::Scene("stop here".into()))
    })
    .unwrap_err();
    assert_eq!(calls, 1);
    assert!(err.to_string().contains("stop here"));
}
