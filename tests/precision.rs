//! `precision = bf16` with the published weights: against fp32 and the golden fixtures, its
//! determinism, and the option's errors; likewise `conv = fast` against `conv = direct`.

mod common;

use cdsmvs::engine::{BackendKind, Engine, EngineOptions};
use cdsmvs::io::models::ModelSet;
use cdsmvs::native::{Bf16, ConvAlgorithm, CpuLevel, Precision};
use common::{assert_meets_fixture, fixture_problem, official_models, percentile, shared_file, Npz};

/// The accuracy goal of docs/precision.md, in depth intervals: p99 and p99.9 of |bf16 - x|.
const P99: f64 = 0.05;
const P999: f64 = 0.2;

/// p99 and p99.9 of `|a - b| / iv`.
fn errors(a: impl Iterator<Item = f64>, b: impl Iterator<Item = f64>, iv: f64) -> (f64, f64) {
    let err: Vec<f64> = a.zip(b).map(|(a, b)| (a - b).abs() / iv).collect();
    (percentile(err.clone(), 99.0), percentile(err, 99.9))
}

fn options(precision: Precision, threads: usize) -> EngineOptions {
    EngineOptions {
        threads,
        backend: BackendKind::Native,
        lean_memory: Some(false),
        precision,
        ort_library: common::ort_library(),
        ..Default::default()
    }
}

fn check_fixture(name: &str) {
    if Bf16::here().is_none() {
        eprintln!("skipping: this CPU lacks AVX512_BF16, bf16 is not checked");
        return;
    }
    let (Some(models), Some(path)) = (official_models(), shared_file(&format!("fixtures/official/{name}")))
    else {
        return;
    };
    let npz = Npz::open(&path);
    let problem = fixture_problem(&npz);
    let iv = problem.range.interval;
    let run = |p: Precision| Engine::new(ModelSet::open(&models).unwrap(), options(p, 2)).unwrap();
    let fp32 = run(Precision::Fp32).estimate(&problem).unwrap();
    let engine = run(Precision::Bf16);
    let bf16 = engine.estimate(&problem).unwrap();
    // Deterministic: the same bits again, and with one thread as with two.
    assert!(engine.estimate(&problem).unwrap().depth == bf16.depth, "{name}: two bf16 estimates differ");
    let one = Engine::new(ModelSet::open(&models).unwrap(), options(Precision::Bf16, 1)).unwrap();
    assert!(one.estimate(&problem).unwrap().depth == bf16.depth, "{name}: bf16 on 1 and 2 threads differs");
    assert!(bf16.depth != fp32.depth, "{name}: bf16 computed exactly what fp32 did");
    let f = |d: &ndarray::Array2<f32>| d.iter().map(|v| f64::from(*v)).collect::<Vec<_>>();
    let (p99, p999) = errors(f(&bf16.depth).into_iter(), f(&fp32.depth).into_iter(), iv);
    eprintln!("{name}: bf16 vs fp32 refined depth p99 {p99:.4} p99.9 {p999:.4} intervals");
    assert!(p99 <= P99 && p999 <= P999, "{name}: bf16 vs fp32 p99 {p99} p99.9 {p999}");
    let want = npz.get("depth");
    let (q99, q999) = errors(f(&bf16.depth).into_iter(), want.iter().copied(), iv);
    let (r99, r999) = errors(f(&fp32.depth).into_iter(), want.iter().copied(), iv);
    eprintln!(
        "{name}: vs fixture: bf16 p99 {q99:.4} p99.9 {q999:.4}, fp32 p99 {r99:.4} p99.9 {r999:.4} intervals"
    );
    assert!(q99 <= P99 && q999 <= P999, "{name}: bf16 vs fixture p99 {q99} p99.9 {q999}");
    // Confidence stays close (it is computed in fp32 from the bf16 path's probabilities).
    for s in 0..3 {
        let (a, b) = (&bf16.stages[s].confidence, &fp32.stages[s].confidence);
        let err: Vec<f64> = a.iter().zip(b.iter()).map(|(a, b)| f64::from((a - b).abs())).collect();
        let p = percentile(err, 99.0);
        eprintln!("{name}: stage {} confidence bf16 vs fp32 p99 {p:.2e}", s + 1);
        assert!(p <= 0.02, "{name}: stage {} confidence p99 {p}", s + 1);
    }
}

#[test]
fn bf16_ref0_640x512_meets_fp32_and_fixture() {
    check_fixture("dtu_scan24_ref0_640x512_v5.npz");
}

#[test]
fn bf16_ref30_640x512_meets_fp32_and_fixture() {
    check_fixture("dtu_scan24_ref30_640x512_v5.npz");
}

/// bf16 is refused by name with the onnx backend, the device path, levels below AVX-512 and on
/// CPUs without AVX512_BF16; fp32 stays the default.
#[test]
fn precision_option_errors() {
    assert_eq!(EngineOptions::default().precision, Precision::Fp32);
    let bf16 = EngineOptions { precision: Precision::Bf16, ..Default::default() };
    let e = EngineOptions { backend: BackendKind::Onnx, ..bf16.clone() }.validate().unwrap_err().to_string();
    assert!(e.contains("precision = bf16") && e.contains("native kernels only"), "{e}");
    let e = EngineOptions { warp: cdsmvs::engine::WarpPath::Graph, ..bf16.clone() }
        .validate()
        .unwrap_err()
        .to_string();
    assert!(e.contains("precision = bf16"), "{e}");
    match Bf16::here() {
        Some(_) => {
            bf16.validate().unwrap();
            if CpuLevel::Avx2.isa().is_ok() {
                let e = EngineOptions { cpu_level: CpuLevel::Avx2, ..bf16.clone() }.validate().unwrap_err();
                let e = e.to_string();
                assert!(e.contains("precision = bf16") && e.contains("AVX2+FMA"), "{e}");
            }
        }
        None => {
            let e = bf16.validate().unwrap_err().to_string();
            assert!(e.contains("lacks AVX512_BF16") && e.contains("it has"), "{e}");
        }
    }
    assert!(EngineOptions { cpu_level: CpuLevel::Portable, ..bf16 }.validate().is_err());
}

/// The accuracy goal of the fast convolutions (docs/precision.md), in depth intervals: p99 and
/// p99.9 of |fast - direct|.
const FAST_P99: f64 = 0.01;
const FAST_P999: f64 = 0.03;

fn check_fast(name: &str) {
    let (Some(models), Some(path)) = (official_models(), shared_file(&format!("fixtures/official/{name}")))
    else {
        return;
    };
    if !cdsmvs::native::NativeBackend::available() {
        eprintln!("skipping: no AVX-512 or AVX2 here, the native kernels are not checked");
        return;
    }
    let npz = Npz::open(&path);
    let problem = fixture_problem(&npz);
    let iv = problem.range.interval;
    let run = |conv: ConvAlgorithm, threads: usize| {
        let o = EngineOptions { conv, ..options(Precision::Fp32, threads) };
        Engine::new(ModelSet::open(&models).unwrap(), o).unwrap()
    };
    let direct = run(ConvAlgorithm::Direct, 2).estimate(&problem).unwrap();
    let engine = run(ConvAlgorithm::Fast, 2);
    let fast = engine.estimate(&problem).unwrap();
    // Deterministic: the same bits again, and with one thread as with two.
    assert!(engine.estimate(&problem).unwrap().depth == fast.depth, "{name}: two fast estimates differ");
    let one = run(ConvAlgorithm::Fast, 1).estimate(&problem).unwrap();
    assert!(one.depth == fast.depth, "{name}: fast on 1 and 2 threads differs");
    assert!(fast.depth != direct.depth, "{name}: fast computed exactly what direct did");
    let f = |d: &ndarray::Array2<f32>| d.iter().map(|v| f64::from(*v)).collect::<Vec<_>>();
    let (p99, p999) = errors(f(&fast.depth).into_iter(), f(&direct.depth).into_iter(), iv);
    eprintln!("{name}: fast vs direct refined depth p99 {p99:.4} p99.9 {p999:.4} intervals");
    assert!(p99 <= FAST_P99 && p999 <= FAST_P999, "{name}: fast vs direct p99 {p99} p99.9 {p999}");
    // The golden fixture at its own tolerances, as direct meets it.
    assert_meets_fixture(&format!("{name} conv=fast"), &fast, &problem, &npz);
}

#[test]
fn fast_conv_ref0_640x512_meets_direct_and_fixture() {
    check_fast("dtu_scan24_ref0_640x512_v5.npz");
}

#[test]
fn fast_conv_ref30_640x512_meets_direct_and_fixture() {
    check_fast("dtu_scan24_ref30_640x512_v5.npz");
}

/// `conv` parses by name, defaults to fast, and an unknown name is refused on the command line.
#[test]
fn conv_option_parses_and_defaults_to_fast() {
    assert_eq!(EngineOptions::default().conv, ConvAlgorithm::Fast);
    assert_eq!("direct".parse::<ConvAlgorithm>().unwrap(), ConvAlgorithm::Direct);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"))
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/examples/synthetic"))
        .args(["--out", "/nonexistent-cdsmvs/x.ply", "--conv", "fft"])
        .output()
        .expect("run cdsmvs-run");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && !err.contains("panicked"), "{err}");
    assert!(err.contains("--conv") && err.contains("expected direct or fast"), "{err}");
}
