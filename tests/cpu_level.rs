//! `cpu_level` (`--cpu-level`): the native kernels at a chosen instruction set, per engine.

mod common;

use std::path::PathBuf;
use std::process::Command;

use cdsmvs::engine::{BackendKind, Engine, EngineOptions, Resolution};
use cdsmvs::io::models::ModelSet;
use cdsmvs::native::{ConvAlgorithm, CpuLevel};
use cdsmvs::scene::{Scene, SceneOptions};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn engine(level: CpuLevel, conv: ConvAlgorithm) -> Engine {
    let opts = EngineOptions {
        conv,
        resolution: Resolution::MaxSize(320),
        views: 3,
        threads: 2,
        backend: BackendKind::Native,
        cpu_level: level,
        ort_library: common::ort_library(),
        ..EngineOptions::default()
    };
    Engine::new(ModelSet::open(root().join("models")).expect("bundled models"), opts).expect("engine")
}

/// Engines at different levels live side by side in one process (the level is the engine's,
/// not the process's); the vector levels agree bit for bit, the portable one to rounding: with
/// direct convolutions within 1e-3 intervals p99, with the fast ones (whose transforms amplify
/// the portable tiles' unfused rounding, 1.5e-3 measured) within their accuracy goal, 0.01.
#[test]
fn engines_at_different_levels_in_one_process() {
    for conv in [ConvAlgorithm::Direct, ConvAlgorithm::Fast] {
        levels_agree(conv);
    }
}

fn levels_agree(conv: ConvAlgorithm) {
    let scene = Scene::open(root().join("examples/synthetic"), &SceneOptions::default()).expect("scene");
    let levels: Vec<CpuLevel> = [CpuLevel::Avx512, CpuLevel::Avx2, CpuLevel::Portable]
        .into_iter()
        .filter(|l| {
            let ok = l.isa().is_ok();
            if !ok {
                eprintln!("no {l} here: not checked");
            }
            ok
        })
        .collect();
    let engines: Vec<Engine> = levels.iter().map(|&l| engine(l, conv)).collect();
    let problem = engines[0].problem(&scene, 1).expect("problem");
    let iv = problem.range.interval;
    let depths: Vec<_> = engines.iter().map(|e| e.estimate(&problem).expect("estimate").depth).collect();
    let first = &depths[0];
    for (level, d) in levels.iter().zip(&depths) {
        if *level == CpuLevel::Portable {
            let mut err: Vec<f64> = d.iter().zip(first).map(|(a, b)| f64::from((a - b).abs()) / iv).collect();
            err.sort_by(f64::total_cmp);
            let p99 = err[err.len() * 99 / 100];
            eprintln!("{conv}: portable vs {}: p99 {p99:.2e} intervals", levels[0]);
            let most = if conv == ConvAlgorithm::Direct { 1e-3 } else { 0.01 };
            assert!(p99 <= most, "{conv}: portable kernels differ from {}: p99 {p99} intervals", levels[0]);
        } else {
            assert!(d == first, "{conv}: {level} differs from {}", levels[0]);
        }
    }
}

#[test]
fn levels_the_cpu_lacks_and_unknown_names_are_errors() {
    for level in [CpuLevel::Auto, CpuLevel::Avx512, CpuLevel::Avx2, CpuLevel::Portable] {
        let r = EngineOptions { cpu_level: level, ..Default::default() }.validate();
        // Validation refuses exactly the levels this CPU lacks, naming the option.
        match level.isa() {
            Ok(_) => r.expect("a level the CPU has is accepted"),
            Err(_) => assert!(r.unwrap_err().to_string().contains("cpu_level")),
        }
    }
    let out = Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"))
        .arg(root().join("examples/synthetic"))
        .args(["--out", "/nonexistent-cdsmvs/x.ply", "--cpu-level", "sse9"])
        .output()
        .expect("run cdsmvs-run");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && !err.contains("panicked"), "{err}");
    assert!(err.contains("cpu-level") && err.contains("avx2"), "{err}");
}
