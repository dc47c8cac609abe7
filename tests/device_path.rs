//! The device path (`--warp graph`) on the CPU provider: the stage graphs' warping and cost
//! volume against the engine's Rust warping and cost accumulation, the whole path against the
//! golden fixtures, and its errors.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use cdsmvs::engine::buffers::Pool;
use cdsmvs::engine::cascade::stage_hypotheses;
use cdsmvs::engine::warp::{
    accumulate_cost, pair_entropy, pixel_major, CostSource, PaddedPixels, WarpMatrix,
};
use cdsmvs::engine::{Backend, BackendKind, Engine, EngineOptions, Tuning, WarpPath, Work};
use cdsmvs::io::models::ModelSet;
use cdsmvs::onnx::graph_path::DEVICE_GRAPHS;
use cdsmvs::onnx::{Device, OnnxBackend};
use cdsmvs::Error;
use common::{assert_meets_fixture, fixture_problem, official_models, percentile, shared_file, Npz};
use ndarray::{s, Array2, Array4};

const FIXTURE: &str = "fixtures/official/dtu_scan24_ref0_640x512_v5.npz";

fn options(warp: WarpPath) -> EngineOptions {
    EngineOptions { threads: 2, backend: BackendKind::Onnx, warp, ..Default::default() }
}

/// Deterministic feature-like values in (-1, 1).
fn features(seed: u64, shape: (usize, usize, usize, usize)) -> Array4<f32> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    Array4::from_shape_simple_fn(shape, || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        ((x >> 40) as f32 / (1u64 << 24) as f32 * 4.0 - 2.0).tanh()
    })
}

/// `stageN_volume` on the CPU provider against the engine's own stage: Rust entropy, the
/// `stageN_vis` graph, the visibility weighting and the Rust cost accumulation, on the fixture's
/// cameras (part of every warp falls outside its source) and the cascade's hypotheses.
#[test]
fn volume_graph_matches_rust_warp_and_cost() {
    let (Some(models), Some(path)) = (official_models(), shared_file(FIXTURE)) else { return };
    let npz = Npz::open(&path);
    let problem = fixture_problem(&npz);
    let set = ModelSet::open(&models).unwrap();
    let graph = OnnxBackend::open(&set, &options(WarpPath::Graph), &Tuning::default()).unwrap();
    let host = OnnxBackend::open(&set, &options(WarpPath::Host), &Tuning::default()).unwrap();
    let pool = Pool::default();
    let work = Work { pool: &pool, lean: false };
    let (_, hh, ww) = problem.images[0].dim();
    let npairs = problem.images.len() - 1;
    let mut prev: Option<Array2<f32>> = None;
    for (s, c) in [(0usize, 32usize), (1, 16), (2, 8)] {
        let (hs, ws) = (hh >> (3 - s), ww >> (3 - s));
        let d = [48, 32, 8][s];
        let hyp = stage_hypotheses(
            &problem.range,
            s + 1,
            prev.as_ref().map(|p| p.view()),
            d,
            [4.0, 1.5, 0.75][s],
            hh,
            ww,
        )
        .unwrap();
        let warps: Vec<WarpMatrix> = (1..=npairs)
            .map(|i| WarpMatrix::for_stage(&problem.cameras[0], &problem.cameras[i], s + 1).unwrap())
            .collect();
        let refs = features(10 + s as u64, (npairs, c, hs, ws));
        let srcs = features(20 + s as u64, (npairs, c, hs, ws));
        let curv = features(30 + s as u64, (npairs, 1, hs, ws)).mapv(f32::abs);

        // The engine's host path.
        let ref_px: Vec<_> = (0..npairs).map(|i| pixel_major(refs.slice(s![i, .., .., ..]))).collect();
        let src_px: Vec<_> =
            (0..npairs).map(|i| PaddedPixels::from_chw(srcs.slice(s![i, .., .., ..]))).collect();
        let hw = hs * ws;
        let mut entropy = vec![0f32; npairs * hw];
        for (i, e) in entropy.chunks_mut(hw).enumerate() {
            pair_entropy(&src_px[i], &ref_px[i], &warps[i], hyp.view(), e).unwrap();
        }
        let curvature: Vec<f32> = curv.iter().copied().collect();
        let vis = host.visibility(s, &entropy, &curvature, npairs, (hs, ws), work).unwrap();
        let weights: Vec<Vec<f32>> = (0..npairs)
            .map(|i| {
                let mut w = ref_px[i].to_vec();
                for p in 0..hw {
                    let sum: f32 = (0..npairs).map(|j| vis[j * hw + p]).sum();
                    let k = vis[i * hw + p] / (sum + 1e-6);
                    w[p * c..(p + 1) * c].iter_mut().for_each(|v| *v *= k);
                }
                w
            })
            .collect();
        let sources: Vec<CostSource<'_>> =
            (0..npairs).map(|i| CostSource { src: &src_px[i], m: warps[i], weights: &weights[i] }).collect();
        let mut want = vec![0f32; c * d * hw];
        accumulate_cost(&sources, hyp.view(), &mut want).unwrap();

        let got =
            graph.run_stage_volume(s, refs.view(), curv.view(), srcs.view(), &warps, hyp.view()).unwrap();
        assert_eq!(got.shape(), &[1, c, d, hs, ws]);
        let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
        let zeros = want.iter().filter(|v| **v == 0.0).count();
        let err = got.iter().zip(&want).fold(0f32, |m, (a, b)| m.max((a - b).abs())) / scale;
        eprintln!("stage {}: max |graph - rust| / max |rust| = {err:.2e}; {zeros} zero samples", s + 1);
        assert!(zeros > 0, "stage {}: no warp falls outside its source", s + 1);
        assert!(err <= 1e-4, "stage {}: the graph's cost volume differs from the Rust one by {err}", s + 1);
        prev =
            Some(Array2::from_shape_fn((hs, ws), |(y, x)| hyp[[d / 2, y, x]] + 3.0 * ((x + y) % 5) as f32));
    }
}

/// `--backend onnx --warp graph` against the golden fixtures with the tolerances of
/// tests/engine_fixture.rs, and against the host path.
fn check_fixture(name: &str) {
    let (Some(models), Some(path)) = (official_models(), shared_file(&format!("fixtures/official/{name}")))
    else {
        return;
    };
    let npz = Npz::open(&path);
    let problem = fixture_problem(&npz);
    let open = |warp| Engine::new(ModelSet::open(&models).unwrap(), options(warp)).unwrap();
    let est = open(WarpPath::Graph).estimate(&problem).unwrap();
    assert_meets_fixture(&format!("{name} device path"), &est, &problem, &npz);
    let host = open(WarpPath::Host).estimate(&problem).unwrap();
    let iv = problem.range.interval;
    let err: Vec<f64> = est
        .depth
        .iter()
        .zip(host.depth.iter())
        .map(|(a, b)| (f64::from(*a) - f64::from(*b)).abs() / iv)
        .collect();
    let p99 = percentile(err, 99.0);
    eprintln!("{name}: device path vs host path refined depth p99 {p99:.5} intervals");
    assert!(p99 <= 0.01, "{name}: device and host paths differ: p99 {p99}");
}

#[test]
fn device_path_ref0_matches_published_model() {
    check_fixture("dtu_scan24_ref0_640x512_v5.npz");
}

#[test]
fn device_path_ref30_matches_published_model() {
    check_fixture("dtu_scan24_ref30_640x512_v5.npz");
}

/// A copy of `models` whose manifest lists no device graph (an export before manifest version 5).
fn without_device_graphs(models: &Path, dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let text = std::fs::read_to_string(models.join("manifest.json")).unwrap();
    let mut m: serde_json::Value = serde_json::from_str(&text).unwrap();
    let graphs = m["graphs"].as_object_mut().unwrap();
    for key in DEVICE_GRAPHS {
        graphs.remove(key);
    }
    for g in graphs.values() {
        let f = g["file"].as_str().unwrap();
        std::fs::copy(models.join(f), dir.join(f)).unwrap();
    }
    m["version"] = 4.into();
    m.as_object_mut().unwrap().remove("device_graphs");
    std::fs::write(dir.join("manifest.json"), serde_json::to_string_pretty(&m).unwrap()).unwrap();
    dir.to_path_buf()
}

#[test]
fn device_path_without_its_graphs_is_a_named_error() {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    let dir = std::env::temp_dir().join(format!("cdsmvs_no_device_graphs_{}", std::process::id()));
    let old = without_device_graphs(&models, &dir);
    // Every other path still works on it.
    let host = Engine::new(ModelSet::open(&old).unwrap(), options(WarpPath::Host));
    assert!(host.is_ok(), "the host path needs no device graph: {:?}", host.err());
    match Engine::new(ModelSet::open(&old).unwrap(), options(WarpPath::Graph)) {
        Err(Error::Model(msg)) => {
            for want in ["--warp graph", "stage1_volume", "python -m cdsmvs.export", "--warp host"] {
                assert!(msg.contains(want), "{msg:?} lacks {want:?}");
            }
        }
        Err(other) => panic!("expected a model error, got {other:?}"),
        Ok(_) => panic!("the device path opened without its graphs"),
    }
    // The command line: exit status 1, the same message, nothing written.
    let out_ply = dir.join("fused.ply");
    let out = Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"))
        .args(["examples/synthetic", "--max-size", "320", "--backend", "onnx", "--warp", "graph", "-q"])
        .arg("--models")
        .arg(&old)
        .arg("--out")
        .arg(&out_ply)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("python -m cdsmvs.export"), "{stderr}");
    assert!(!out_ply.exists());
    // A changed device graph is refused like any other.
    let changed = dir.join("changed");
    let _ = std::fs::remove_dir_all(&changed);
    std::fs::create_dir_all(&changed).unwrap();
    for e in std::fs::read_dir(&models).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, changed.join(p.file_name().unwrap())).unwrap();
    }
    let f = changed.join("stage2_volume.onnx");
    let mut bytes = std::fs::read(&f).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&f, bytes).unwrap();
    match Engine::new(ModelSet::open(&changed).unwrap(), options(WarpPath::Graph)) {
        Err(Error::Model(msg)) => assert!(msg.contains("checksum"), "{msg}"),
        other => panic!("expected a checksum error, got {:?}", other.err()),
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn warp_option_parses_and_resolves() {
    for (text, want) in [("auto", WarpPath::Auto), ("HOST", WarpPath::Host), (" graph", WarpPath::Graph)] {
        assert_eq!(text.parse::<WarpPath>().unwrap(), want);
        assert_eq!(want.name().parse::<WarpPath>().unwrap(), want);
    }
    assert!(matches!("gpu".parse::<WarpPath>(), Err(Error::InvalidOption { name: "warp", .. })));
    let auto = |device| EngineOptions { device, ..Default::default() }.graph_warp();
    assert!(auto(Device::Cuda(0)) && auto(Device::TensorRt(1)) && auto(Device::CoreMl));
    assert!(!auto(Device::Cpu) && !auto(Device::OpenVino));
    let forced = EngineOptions { warp: WarpPath::Graph, ..Default::default() };
    assert!(forced.graph_warp());
    let host = EngineOptions { warp: WarpPath::Host, device: Device::Cuda(0), ..Default::default() };
    assert!(!host.graph_warp());
    // The native kernels have no device path.
    let native = EngineOptions { warp: WarpPath::Graph, backend: BackendKind::Native, ..Default::default() };
    assert!(matches!(native.validate(), Err(Error::InvalidOption { name: "warp", .. })));
}
