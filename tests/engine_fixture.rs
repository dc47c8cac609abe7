//! The Rust engine with the published weights (exported to ONNX) against the golden fixtures.

mod common;

use cdsmvs::engine::cascade::BaseRange;
use cdsmvs::engine::{DepthProblem, Engine, EngineOptions, Tuning};
use cdsmvs::io::models::ModelSet;
use common::{fixture_camera, official_models, shared_file, Npz};
use ndarray::{s, Array3};

fn percentile(mut v: Vec<f64>, p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let idx = ((v.len() - 1) as f64 * p / 100.0).round() as usize;
    v[idx]
}

fn check_fixture(name: &str) {
    let (Some(models), Some(path)) = (official_models(), shared_file(&format!("fixtures/official/{name}")))
    else {
        return;
    };
    let npz = Npz::open(&path);
    let images = npz.f32("images");
    let v = images.shape()[0];
    let problem = DepthProblem {
        images: (0..v)
            .map(|i| images.slice(s![i, .., .., ..]).to_owned().into_dimensionality().unwrap())
            .collect::<Vec<Array3<f32>>>(),
        cameras: (0..v).map(|i| fixture_camera(&npz, i)).collect(),
        range: {
            let dv = npz.get("depth_values");
            let n = dv.len();
            BaseRange {
                depth_min: dv[[0]],
                interval: dv[[1]] - dv[[0]],
                depth_max: dv[[n - 1]],
                num: n as u32,
            }
        },
        reference: 0,
        view_indices: (0..v).collect(),
        content_size: None,
    };
    // Both paths: the native kernels (where the CPU has AVX-512), also as large images run
    // them (lean: pairs one after another, buffers freed between steps), and the ONNX graphs.
    for (native, lean) in [(true, false), (true, true), (false, false)] {
        let tuning = Tuning { native_kernels: native, lean_memory: Some(lean), ..Tuning::default() };
        let options = EngineOptions { threads: 2, ..Default::default() };
        let engine = Engine::with_tuning(ModelSet::open(&models).unwrap(), options, tuning).unwrap();
        assert_eq!(engine.uses_native_kernels(), native && cdsmvs::native::conv::native_available());
        if native && !engine.uses_native_kernels() {
            eprintln!("{name}: no AVX-512 here; the native kernels are not checked");
            continue;
        }
        check_estimate(&format!("{name} native={native} lean={lean}"), &engine, &problem, &npz);
    }
}

fn check_estimate(name: &str, engine: &Engine, problem: &DepthProblem, npz: &Npz) {
    let est = engine.estimate(problem).unwrap();
    // The parallel schedule must not show in the result.
    let again = engine.estimate(problem).unwrap();
    assert!(est.depth == again.depth, "{name}: two estimates of one problem differ");
    let iv = problem.range.interval;
    let want = npz.get("depth");
    assert_eq!(est.depth.dim(), (want.shape()[0], want.shape()[1]));
    let err: Vec<f64> =
        est.depth.iter().zip(want.iter()).map(|(a, b)| (f64::from(*a) - b).abs() / iv).collect();
    let (p99, p999) = (percentile(err.clone(), 99.0), percentile(err, 99.9));
    eprintln!("{name}: refined depth |error| p99 {p99:.5} p99.9 {p999:.5} intervals");
    assert!(p99 <= 0.01 && p999 <= 0.05, "{name}: p99 {p99} p99.9 {p999}");
    for s in 0..3 {
        let want = npz.get(&format!("stage{}_confidence", s + 1));
        let got = &est.stages[s].confidence;
        assert_eq!(got.len(), want.len());
        let err: Vec<f64> = got.iter().zip(want.iter()).map(|(a, b)| (f64::from(*a) - b).abs()).collect();
        let p = percentile(err, 99.9);
        eprintln!("{name}: stage {} confidence p99.9 {p:.2e}", s + 1);
        assert!(p <= 5e-3, "{name} stage {} confidence p99.9 {p}", s + 1);
    }
}

#[test]
fn ref0_640x512_matches_published_model() {
    check_fixture("dtu_scan24_ref0_640x512_v5.npz");
}

#[test]
fn ref30_640x512_matches_published_model() {
    check_fixture("dtu_scan24_ref30_640x512_v5.npz");
}
