//! Views whose pixels are only in memory: an image cache holding their decoded images gives the
//! problems a scene read from files gives, and the image files are never opened.

mod common;

use std::path::PathBuf;
use std::sync::Arc;

use cdsmvs::engine::{Engine, EngineOptions, ImageCache, Resolution};
use cdsmvs::io::images::load_rgb8;
use cdsmvs::io::models::ModelSet;
use cdsmvs::scene::{Scene, SceneOptions};

#[test]
fn decoded_images_in_a_cache_stand_in_for_the_files() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let scene =
        Scene::open(root.join("examples/synthetic"), &SceneOptions::default()).expect("example scene");
    let pixels: Vec<Arc<_>> =
        scene.views.iter().map(|v| Arc::new(load_rgb8(&v.image_path).expect("decode"))).collect();
    let mut memory = scene.clone();
    for v in &mut memory.views {
        v.image_path = PathBuf::from(format!("/nonexistent/{}.jpg", v.name));
    }
    let bytes: usize = pixels.iter().map(|p| p.len()).sum();
    // Downscaled (the cache then keeps the smaller resized inputs) and at the images' own size.
    for resolution in [Resolution::MaxSize(320), Resolution::Pad { max_size: None }] {
        let models = ModelSet::open(root.join("models")).expect("bundled models");
        let engine = Engine::new(
            models,
            EngineOptions { resolution, views: 3, ort_library: common::ort_library(), ..Default::default() },
        )
        .expect("engine");
        let mut cache = ImageCache::new(bytes);
        for (i, p) in pixels.iter().enumerate() {
            assert!(cache.insert_decoded(i, p.clone()));
        }
        // Twice over the views: first from the decoded images, then from what replaced them.
        for r in (0..scene.views.len()).chain(0..scene.views.len()) {
            let fresh = engine.problem(&scene, r).expect("problem from the files");
            let held = engine.problem_cached(&memory, r, &mut cache).expect("problem from memory");
            assert_eq!(held.images, fresh.images, "view {r}");
            assert_eq!(held.cameras, fresh.cameras, "view {r}");
            assert_eq!(held.view_indices, fresh.view_indices);
        }
        assert!(cache.bytes() <= bytes);
        // Without the images the files are needed, and they are not there.
        let err = engine.problem_cached(&memory, 0, &mut ImageCache::new(bytes)).unwrap_err();
        assert!(err.to_string().contains("/nonexistent/0.jpg"), "{err}");
    }
    // An image larger than the budget is not held.
    let mut small = ImageCache::new(pixels[0].len() - 1);
    assert!(!small.insert_decoded(0, pixels[0].clone()));
    assert_eq!(small.bytes(), 0);
}
