//! The Rust engine with the published weights (exported to ONNX) against the golden fixtures.

mod common;

use cdsmvs::engine::{BackendKind, DepthProblem, Engine, EngineOptions};
use cdsmvs::io::models::ModelSet;
use cdsmvs::native::{ConvAlgorithm, CpuLevel};
use common::{assert_meets_fixture, fixture_problem, official_models, percentile, shared_file, Npz};

fn check_fixture(name: &str) {
    let (Some(models), Some(path)) = (official_models(), shared_file(&format!("fixtures/official/{name}")))
    else {
        return;
    };
    let npz = Npz::open(&path);
    let problem = fixture_problem(&npz);
    // Both backends on the same problem: the native kernels (at the CPU's best level, where it
    // has AVX-512 or AVX2) and ONNX Runtime, each also as large images run them (lean: pairs one
    // after another, buffers freed between steps), against the fixture and against each other;
    // and the native kernels forced to AVX2 + FMA (the path of CPUs without AVX-512); the native
    // kernels with the default fast convolutions and with `--conv direct`.
    let mut depths = Vec::new();
    let mut avx2 = None;
    let mut direct = None;
    for (backend, level, lean, conv) in [
        (BackendKind::Native, CpuLevel::Auto, false, ConvAlgorithm::Fast),
        (BackendKind::Native, CpuLevel::Auto, true, ConvAlgorithm::Fast),
        (BackendKind::Native, CpuLevel::Avx2, false, ConvAlgorithm::Fast),
        (BackendKind::Native, CpuLevel::Auto, false, ConvAlgorithm::Direct),
        (BackendKind::Onnx, CpuLevel::Auto, false, ConvAlgorithm::Fast),
        (BackendKind::Onnx, CpuLevel::Auto, true, ConvAlgorithm::Fast),
    ] {
        if backend == BackendKind::Native && level.isa().is_err() {
            eprintln!("{name}: no {level} here; the native backend at {level} is not checked");
            continue;
        }
        if backend == BackendKind::Native && !cdsmvs::native::NativeBackend::available() {
            eprintln!("{name}: no AVX-512 or AVX2 here; the native backend is not checked");
            continue;
        }
        let options = EngineOptions {
            threads: 2,
            backend,
            lean_memory: Some(lean),
            cpu_level: level,
            conv,
            ort_library: common::ort_library(),
            ..Default::default()
        };
        let engine = Engine::new(ModelSet::open(&models).unwrap(), options).unwrap();
        assert_eq!(engine.backend(), backend);
        let depth = check_estimate(
            &format!("{name} {backend} cpu-level={level} lean={lean} conv={conv}"),
            &engine,
            &problem,
            &npz,
        );
        if level == CpuLevel::Avx2 {
            avx2 = Some(depth);
        } else if conv == ConvAlgorithm::Direct {
            direct = Some(depth);
        } else {
            depths.push((backend, lean, depth));
        }
    }
    // Forced AVX2 computes what AVX-512 computes, bit for bit (the same fused multiply-adds in
    // the same order; see `native::conv::tile`).
    if let (Some(avx2), Ok(_)) = (&avx2, CpuLevel::Avx512.isa()) {
        let (_, _, native) = &depths[0];
        assert!(avx2 == native, "{name}: native at avx2 differs from native at avx512");
    }
    // The fast convolutions change the numbers (they ran), by far less than the fixture allows.
    if let (Some(direct), Some((_, _, fast))) = (&direct, depths.first()) {
        let iv = problem.range.interval;
        let err: Vec<f64> =
            direct.iter().zip(fast.iter()).map(|(a, b)| (f64::from(*a) - f64::from(*b)).abs() / iv).collect();
        let p99 = percentile(err, 99.0);
        eprintln!("{name}: native fast vs direct refined depth p99 {p99:.5} intervals");
        assert!(direct != fast && p99 <= 0.01, "{name}: fast vs direct p99 {p99} intervals");
    }
    // Lean or not, a backend computes the same depth; the two backends agree closely.
    for (b, lean, d) in &depths {
        let (_, _, first) = depths.iter().find(|(b2, _, _)| b2 == b).unwrap();
        assert!(d == first, "{name}: {b} lean={lean} differs from {b} not lean");
    }
    if let [(_, _, native), .., (_, _, onnx)] = depths.as_slice() {
        let iv = problem.range.interval;
        let err: Vec<f64> =
            native.iter().zip(onnx.iter()).map(|(a, b)| (f64::from(*a) - f64::from(*b)).abs() / iv).collect();
        let p99 = percentile(err, 99.0);
        eprintln!("{name}: native vs onnx refined depth p99 {p99:.5} intervals");
        assert!(p99 <= 0.01, "{name}: native and onnx backends differ: p99 {p99} intervals");
    }
}

fn check_estimate(name: &str, engine: &Engine, problem: &DepthProblem, npz: &Npz) -> ndarray::Array2<f32> {
    let est = engine.estimate(problem).unwrap();
    // The parallel schedule must not show in the result.
    let again = engine.estimate(problem).unwrap();
    assert!(est.depth == again.depth, "{name}: two estimates of one problem differ");
    assert_meets_fixture(name, &est, problem, npz);
    est.depth
}

#[test]
fn ref0_640x512_matches_published_model() {
    check_fixture("dtu_scan24_ref0_640x512_v5.npz");
}

#[test]
fn ref30_640x512_matches_published_model() {
    check_fixture("dtu_scan24_ref30_640x512_v5.npz");
}
