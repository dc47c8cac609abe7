//! Devices: `--device` parsing and its errors, a provider the loaded ONNX Runtime lacks failing
//! with the install command (non-zero exit, no output written), and OpenVINO's CPU runtime against
//! the golden fixtures.

mod common;

use std::path::PathBuf;
use std::process::Command;

use cdsmvs::engine::{BackendKind, Engine, EngineOptions};
use cdsmvs::io::models::ModelSet;
use cdsmvs::onnx::device::{available_providers, openvino_available, openvino_cpu};
use cdsmvs::onnx::runtime::{environment, loaded_library};
use cdsmvs::onnx::Device;
use cdsmvs::Error;
use common::{assert_meets_fixture, fixture_problem, official_models, shared_file, Npz};

#[test]
fn device_lists_parse() {
    let ok = [
        ("cpu", vec![Device::Cpu]),
        ("CUDA", vec![Device::Cuda(0)]),
        ("cuda:1", vec![Device::Cuda(1)]),
        ("cuda:0,1", vec![Device::Cuda(0), Device::Cuda(1)]),
        ("cuda:0, cuda:2", vec![Device::Cuda(0), Device::Cuda(2)]),
        ("tensorrt:1,3", vec![Device::TensorRt(1), Device::TensorRt(3)]),
        ("cuda:0,tensorrt:1", vec![Device::Cuda(0), Device::TensorRt(1)]),
        ("openvino", vec![Device::OpenVino]),
        ("coreml", vec![Device::CoreMl]),
    ];
    for (text, want) in ok {
        assert_eq!(Device::parse_list(text).unwrap(), want, "{text}");
    }
    for d in [Device::Cpu, Device::Cuda(3), Device::TensorRt(0), Device::OpenVino, Device::CoreMl] {
        assert_eq!(d.name().parse::<Device>().unwrap(), d);
    }
    let bad = [
        ("", "empty"),
        ("cuda:0,", "empty"),
        ("vulkan", "unknown device"),
        ("cuda:x", "not a device index"),
        ("cuda:-1", "not a device index"),
        ("3", "bare index"),
        ("cpu:0", "takes no device index"),
        ("openvino:1", "takes no device index"),
        ("cuda:0,0", "listed twice"),
        ("cuda,cuda:0", "listed twice"),
        ("cuda:0,cpu", "only GPUs"),
        ("openvino,coreml", "only GPUs"),
    ];
    for (text, want) in bad {
        match Device::parse_list(text) {
            Err(Error::InvalidOption { name: "device", msg, .. }) => {
                assert!(msg.contains(want), "{text:?}: {msg}")
            }
            other => panic!("{text:?}: expected an invalid-option error, got {other:?}"),
        }
    }
}

#[test]
fn native_backend_refuses_other_devices() {
    for device in [Device::Cuda(0), Device::OpenVino] {
        let o = EngineOptions { backend: BackendKind::Native, device, ..Default::default() };
        let msg = o.validate().unwrap_err().to_string();
        assert!(msg.contains("CPU only") && msg.contains(&device.name()), "{msg}");
    }
    EngineOptions { backend: BackendKind::Native, ..Default::default() }.validate().unwrap();
    EngineOptions { backend: BackendKind::Onnx, device: Device::Cuda(1), ..Default::default() }
        .validate()
        .unwrap();
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The loaded ONNX Runtime's providers, or `None` (with a reason) when it cannot be loaded.
fn providers() -> Option<Vec<String>> {
    match environment(common::ort_library().as_deref(), 0) {
        Ok(_) => Some(available_providers().expect("list providers")),
        Err(e) => {
            if std::env::var("CI").as_deref() == Ok("true") {
                panic!("ONNX Runtime is required under CI=true: {e}");
            }
            eprintln!("skipping: {e}");
            None
        }
    }
}

/// With the CPU build of ONNX Runtime, asking for a GPU fails before anything runs: one error
/// line naming the missing provider and the install command, a non-zero exit, no output file.
#[test]
fn missing_provider_is_a_named_error_with_the_install_command() {
    let Some(have) = providers() else { return };
    assert!(have.iter().any(|p| p == "CPUExecutionProvider"), "{have:?}");
    let dir = tempfile::tempdir().unwrap();
    for (device, provider, fix) in [
        ("cuda", "CUDAExecutionProvider", "make gpu-runtime"),
        ("cuda:0,1", "CUDAExecutionProvider", "pip install 'onnxruntime-gpu[cuda,cudnn]==1.31.1'"),
        ("tensorrt:1", "TensorrtExecutionProvider", "make gpu-runtime"),
        ("coreml", "CoreMLExecutionProvider", "macOS"),
    ] {
        if have.iter().any(|p| p == provider) {
            eprintln!("{device}: this ONNX Runtime has {provider}; its absence is not checked");
            continue;
        }
        let out = dir.path().join(format!("{}.ply", device.replace([':', ','], "_")));
        let depth = dir.path().join(format!("{}_depth", device.replace([':', ','], "_")));
        let o = Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"))
            .arg(repo().join("examples/synthetic"))
            .args(["--max-size", "320", "--threads", "1", "-q", "--device", device])
            .arg("--out")
            .arg(&out)
            .arg("--depth-dir")
            .arg(&depth)
            .current_dir(repo())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{device}: expected failure:\n{err}");
        assert!(!err.contains("panicked"), "{device}: panic:\n{err}");
        let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("error:")).collect();
        assert_eq!(lines.len(), 1, "{device}: expected one error line:\n{err}");
        let line = lines[0];
        assert!(
            line.contains("device ") && line.contains(provider) && line.contains(fix),
            "{device}: {line}"
        );
        assert!(!out.exists() && !depth.exists(), "{device}: output written despite the error");
    }
    // The library says the same through the API, as a Device error.
    if !have.iter().any(|p| p == "CUDAExecutionProvider") {
        let models = repo().join("models");
        let options = EngineOptions {
            device: Device::Cuda(0),
            threads: 1,
            ort_library: common::ort_library(),
            ..Default::default()
        };
        match Engine::new(ModelSet::open(&models).unwrap(), options) {
            Err(Error::Device { device, msg }) => {
                assert_eq!(device, "cuda:0");
                let lib = loaded_library().unwrap().display().to_string();
                assert!(msg.contains(&lib) && msg.contains("make gpu-runtime"), "{msg}");
            }
            Err(e) => panic!("expected a device error, got {e}"),
            Ok(_) => panic!("a CUDA engine opened on {have:?}"),
        }
    }
}

/// The host CPU's vendor as the kernel reports it (`/proc/cpuinfo`), independent of ONNX Runtime.
fn host_is_intel() -> bool {
    std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|t| t.contains("GenuineIntel"))
}

/// OpenVINO through its ONNX Runtime plugin, in whichever case the host allows: on an Intel CPU
/// (the only vendor the plugin offers) it meets the golden fixtures with the tolerances of the
/// other backends; on any other CPU, the engine and the binary refuse `--device openvino` with the
/// named error that says so and what to use instead. Skips when the plugin is not installed
/// (`make openvino-runtime`), except under CI=true. It prints which case it ran.
#[test]
fn openvino_meets_the_golden_fixtures_or_names_the_cpu_it_cannot_serve() {
    let Some(models) = official_models() else { return };
    let Ok(env) = environment(common::ort_library().as_deref(), 0) else { return };
    if !openvino_available(env, loaded_library()) {
        if std::env::var("CI").as_deref() == Ok("true") {
            panic!("OpenVINO's plugin is required under CI=true (make openvino-runtime)");
        }
        eprintln!("skipping: OpenVINO's plugin is not installed (make openvino-runtime)");
        return;
    }
    let options = EngineOptions {
        threads: 2,
        backend: BackendKind::Onnx,
        device: Device::OpenVino,
        ort_library: common::ort_library(),
        ..Default::default()
    };
    if !host_is_intel() {
        eprintln!("case: a non-Intel CPU, which the plugin does not offer: checking the named error");
        assert!(openvino_cpu(env, loaded_library()).is_err(), "the plugin offers a non-Intel CPU");
        match Engine::new(ModelSet::open(&models).unwrap(), options) {
            Err(Error::Device { device, msg }) => {
                assert_eq!(device, "openvino");
                assert!(msg.contains("offers only Intel devices") && msg.contains("--device cpu"), "{msg}");
            }
            Err(e) => panic!("expected a device error, got {e}"),
            Ok(_) => panic!("an OpenVINO engine opened on a CPU the plugin does not offer"),
        }
        let dir = tempfile::tempdir().unwrap();
        let (out, depth) = (dir.path().join("ov.ply"), dir.path().join("ov_depth"));
        let o = Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"))
            .arg(repo().join("examples/synthetic"))
            .args(["--max-size", "320", "--threads", "1", "-q", "--device", "openvino"])
            .arg("--out")
            .arg(&out)
            .arg("--depth-dir")
            .arg(&depth)
            .current_dir(repo())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && !err.contains("panicked"), "{err}");
        assert!(err.contains("offers only Intel devices"), "{err}");
        assert!(!out.exists() && !depth.exists(), "output written despite the error");
        return;
    }
    eprintln!("case: an Intel CPU, which the plugin offers: checking the golden fixtures");
    openvino_cpu(env, loaded_library()).expect("the plugin offers this Intel CPU");
    let engine = Engine::new(ModelSet::open(&models).unwrap(), options).unwrap();
    for name in ["dtu_scan24_ref0_640x512_v5.npz", "dtu_scan24_ref30_640x512_v5.npz"] {
        let Some(path) = shared_file(&format!("fixtures/official/{name}")) else { return };
        let npz = Npz::open(&path);
        let problem = fixture_problem(&npz);
        let est = engine.estimate(&problem).unwrap();
        let again = engine.estimate(&problem).unwrap();
        assert!(est.depth == again.depth, "{name}: two OpenVINO estimates of one problem differ");
        assert_meets_fixture(&format!("{name} openvino"), &est, &problem, &npz);
    }
}

/// A relative `--ort-library` is made absolute before anything is derived from it: the run works
/// from the folder it is relative to, and OpenVINO's plugin (found beside it) loads instead of
/// being looked for inside ONNX Runtime's own folder.
#[test]
fn a_relative_ort_library_is_made_absolute() {
    let Some(_) = providers() else { return };
    let lib = loaded_library().expect("loaded").to_path_buf();
    let root = repo();
    let Ok(relative) = lib.strip_prefix(&root) else {
        eprintln!("skipping: ONNX Runtime {} is not inside the checkout", lib.display());
        return;
    };
    assert!(relative.is_relative());
    let found = cdsmvs::onnx::runtime::find_onnxruntime(Some(relative), &Default::default());
    // Resolved against the working directory, which for tests is the checkout.
    assert_eq!(found.unwrap(), lib);
    let dir = tempfile::tempdir().unwrap();
    let run = |device: &str, name: &str| {
        let out = dir.path().join(format!("{name}.ply"));
        let o = Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"))
            .arg("examples/synthetic")
            .args(["--max-size", "192", "--views", "3", "--threads", "1", "-q", "--backend", "onnx"])
            .args(["--refs", "0,1", "--num-consistent", "1", "--device", device, "--ort-library"])
            .arg(relative)
            .arg("--out")
            .arg(&out)
            .current_dir(&root)
            .env_remove("ORT_DYLIB_PATH")
            .output()
            .unwrap();
        (o.status.success(), String::from_utf8_lossy(&o.stderr).into_owned(), out)
    };
    let (ok, err, out) = run("cpu", "cpu");
    assert!(ok && out.is_file(), "relative --ort-library on the CPU provider failed:\n{err}");
    let env = environment(common::ort_library().as_deref(), 0).unwrap();
    if !openvino_available(env, loaded_library()) {
        eprintln!("OpenVINO's plugin is not installed: only the CPU provider was checked");
        return;
    }
    let (ok, err, _) = run("openvino", "ov");
    assert!(!err.contains("cannot open shared object"), "the plugin's path was not absolute:\n{err}");
    if host_is_intel() {
        assert!(ok, "OpenVINO with a relative --ort-library failed:\n{err}");
    } else {
        assert!(!ok && err.contains("offers only Intel devices"), "{err}");
    }
}

/// Views dealt over several engines (as `--device cuda:0,1` does, here two CPU engines) come back
/// in the order asked for, with the same estimates as one engine gives; an error of the callback
/// stops the run and is returned.
#[test]
fn dealt_views_come_back_in_order_with_the_same_estimates() {
    use cdsmvs::engine::Resolution;
    use cdsmvs::pipeline::{for_each_estimate, LoadOptions};
    use cdsmvs::Scene;

    if environment(common::ort_library().as_deref(), 0).is_err() {
        return;
    }
    let scene = Scene::open_mvsnet(repo().join("examples/synthetic")).unwrap();
    let open = || {
        let options = EngineOptions {
            views: 3,
            threads: 1,
            resolution: Resolution::Exact(192, 128),
            backend: BackendKind::Onnx,
            ort_library: common::ort_library(),
            ..Default::default()
        };
        Engine::new(ModelSet::open(repo().join("models")).unwrap(), options).unwrap()
    };
    let refs = [4, 0, 6, 2, 1];
    let run = |engines: &[Engine]| {
        let mut got = Vec::new();
        for_each_estimate(engines, &scene, &refs, LoadOptions::default(), |r, est| {
            let (problem, est) = est?;
            assert_eq!(problem.reference, r);
            got.push((r, est.depth));
            Ok(())
        })
        .unwrap();
        got
    };
    let one = run(&[open()]);
    let two = run(&[open(), open()]);
    assert_eq!(one.iter().map(|(r, _)| *r).collect::<Vec<_>>(), refs);
    assert_eq!(two.iter().map(|(r, _)| *r).collect::<Vec<_>>(), refs);
    for ((r, a), (_, b)) in one.iter().zip(&two) {
        assert!(a == b, "view {r}: two engines gave another depth than one");
    }
    // An estimate error stops the run and is returned; a callback error too.
    let engines = [open(), open()];
    let mut seen = 0;
    let res = for_each_estimate(&engines, &scene, &refs, LoadOptions::default(), |_, _| {
        seen += 1;
        if seen == 2 {
            Err(Error::Scene("stop here".into()))
        } else {
            Ok(())
        }
    });
    assert!(matches!(res, Err(Error::Scene(m)) if m == "stop here"));
    assert_eq!(seen, 2);
    // No engine: an error, not a hang.
    assert!(for_each_estimate(&[], &scene, &refs, LoadOptions::default(), |_, _| Ok(())).is_err());
}
