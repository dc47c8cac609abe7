//! The hostile-user cases of issue 17, one test each: every one ends in a named error (non-zero
//! exit, one `error:` line, no panic, no signal, no output or temporary file left) or, for the BOM
//! and a repeated `--refs`, in correct output. CLI cases run the real binary.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use nalgebra::{Matrix3, UnitQuaternion};

#[path = "common/cli.rs"]
mod cli;
mod common;
use cli::{assert_no_temp_files, bin, example, failed_cleanly, files, scene_copy, stderr};

/// Runs the binary and checks it failed cleanly (an exit code, not a signal; one error line; no
/// panic) and quickly; returns its stderr.
fn fails(cmd: &mut Command) -> String {
    let t = Instant::now();
    let o = cmd.output().expect("run cdsmvs-run");
    assert!(t.elapsed() < Duration::from_secs(60), "took {:?}:\n{}", t.elapsed(), stderr(&o));
    failed_cleanly(&o)
}

/// The quick options every estimate here runs with.
const QUICK: [&str; 5] = ["--size", "320x256", "--views", "3", "-q"];

// ---- 1. image bombs -------------------------------------------------------------------------

/// Rewrites the frame size in a JPEG's SOF header.
fn patch_jpeg_size(bytes: &mut [u8], w: u16, h: u16) {
    let mut p = 2;
    while p + 9 < bytes.len() {
        assert_eq!(bytes[p], 0xFF, "marker expected at {p}");
        let m = bytes[p + 1];
        if (0xC0..=0xCF).contains(&m) && ![0xC4, 0xC8, 0xCC].contains(&m) {
            bytes[p + 5..p + 7].copy_from_slice(&h.to_be_bytes());
            bytes[p + 7..p + 9].copy_from_slice(&w.to_be_bytes());
            return;
        }
        p += 2 + usize::from(u16::from_be_bytes([bytes[p + 2], bytes[p + 3]]));
    }
    panic!("no SOF marker");
}

#[test]
fn jpeg_bomb_is_refused_from_its_header() {
    let tmp = tempfile::tempdir().unwrap();
    let s = scene_copy(tmp.path(), 3);
    let img = s.join("images/00000001.jpg");
    let mut bytes = std::fs::read(&img).unwrap();
    for (w, h) in [(65000, 65000), (20000, 20000)] {
        patch_jpeg_size(&mut bytes, w, h);
        std::fs::write(&img, &bytes).unwrap();
        // The decoder itself refuses it (before libjpeg allocates), whoever calls it.
        let e = cdsmvs::io::images::load_rgb8(&img).unwrap_err();
        assert!(matches!(e, cdsmvs::Error::Image { .. }), "{e:?}");
        let msg = e.to_string();
        assert!(msg.contains("00000001.jpg") && msg.contains(&format!("{w}x{h}")), "{msg}");
        assert!(msg.contains("--max-image-pixels"), "{msg}");
        // The run refuses it when the scene is opened, before any work.
        let out = tmp.path().join("o.ply");
        let err = fails(bin().arg(&s).args(QUICK).arg("--out").arg(&out));
        assert!(err.contains("00000001.jpg") && err.contains("above the limit of 100.0 MP"), "{err}");
        assert!(!out.exists());
    }
    // A lower limit refuses the real 640x512 image too.
    patch_jpeg_size(&mut bytes, 640, 512);
    std::fs::write(&img, &bytes).unwrap();
    let err = fails(
        bin().arg(&s).args(QUICK).args(["--max-image-pixels", "1000", "--out"]).arg(tmp.path().join("o.ply")),
    );
    assert!(err.contains("00000000.jpg") && err.contains("--max-image-pixels 327680"), "{err}");
    assert_no_temp_files(tmp.path());
}

#[test]
fn png_bomb_is_refused_from_its_header() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("bomb.png");
    image::RgbImage::new(16, 16).save(&p).unwrap();
    let mut bytes = std::fs::read(&p).unwrap();
    // IHDR: width and height at bytes 16..24, its CRC (over type and data) at 29..33.
    bytes[16..20].copy_from_slice(&60000u32.to_be_bytes());
    bytes[20..24].copy_from_slice(&60000u32.to_be_bytes());
    let mut crc = flate2::Crc::new();
    crc.update(&bytes[12..29]);
    bytes[29..33].copy_from_slice(&crc.sum().to_be_bytes());
    std::fs::write(&p, &bytes).unwrap();
    for e in [cdsmvs::io::images::load_rgb8(&p).unwrap_err(), cdsmvs::io::images::image_size(&p).unwrap_err()]
    {
        let msg = e.to_string();
        assert!(
            msg.contains("bomb.png") && msg.contains("60000x60000") && msg.contains("--max-image-pixels"),
            "{msg}"
        );
    }
}

// ---- 2. threads -----------------------------------------------------------------------------

#[test]
fn absurd_thread_counts_are_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("o.ply");
    for n in ["18446744073709551615", "10000"] {
        let err = fails(bin().arg(example()).args(["--threads", n, "--out"]).arg(&out));
        assert!(err.contains(&format!("threads = {n}")) && err.contains("at most"), "{err}");
    }
    assert!(!out.exists());
}

/// The most threads `cmd`'s process had at once (sampled from /proc every 20 ms), and its output.
#[cfg(target_os = "linux")]
fn peak_threads(cmd: &mut Command) -> (usize, Output) {
    let child =
        cmd.stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped()).spawn().unwrap();
    let status = format!("/proc/{}/status", child.id());
    let (tx, rx) = std::sync::mpsc::channel();
    let sampler = std::thread::spawn(move || {
        let mut peak = 0;
        while rx.try_recv().is_err() {
            if let Ok(text) = std::fs::read_to_string(&status) {
                let n =
                    text.lines().find_map(|l| l.strip_prefix("Threads:")).and_then(|v| v.trim().parse().ok());
                peak = peak.max(n.unwrap_or(0));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        peak
    });
    let out = child.wait_with_output().unwrap();
    tx.send(()).unwrap();
    (sampler.join().unwrap(), out)
}

/// One ONNX Runtime pool for all sessions: `--threads N` gives about N graph threads and N of
/// the engine's own, not N per session (13 sessions made 13 x N before).
#[cfg(target_os = "linux")]
#[test]
fn thread_count_follows_threads_not_the_number_of_sessions() {
    let tmp = tempfile::tempdir().unwrap();
    let n = 16;
    let (peak, out) = peak_threads(
        bin()
            .arg(example())
            .args(["--backend", "onnx", "--max-size", "320", "--disp-thresh", "0.5", "-q", "--threads"])
            .arg(n.to_string())
            .arg("--out")
            .arg(tmp.path().join("o.ply"))
            .arg("--depth-dir")
            .arg(tmp.path().join("d")),
    );
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(peak <= 2 * n + 8, "{peak} threads for --threads {n}");
}

// ---- 3/4. sizes that imply impossible memory ------------------------------------------------

#[test]
fn options_implying_impossible_memory_are_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("o.ply");
    let memory = cdsmvs::limits::physical_memory().unwrap_or(u64::MAX);
    for (args, need) in [
        (&["--size", "64000x64000"][..], cdsmvs::limits::estimate_memory(64000, 64000, 5, &[48, 32, 8], 192)),
        (
            &["--numdepth", "4294967295"][..],
            cdsmvs::limits::estimate_memory(640, 512, 5, &[48, 32, 8], u64::from(u32::MAX)),
        ),
        (
            &["--ndepths", "8000000,8,8"][..],
            cdsmvs::limits::estimate_memory(640, 512, 5, &[8_000_000, 8, 8], 192),
        ),
    ] {
        if need <= memory {
            eprintln!("skipping {args:?}: this machine has {memory} bytes, the options need {need}");
            continue;
        }
        let err = fails(bin().arg(example()).args(args).arg("--out").arg(&out));
        assert!(err.contains("GiB of memory") && err.contains("this machine has"), "{args:?}: {err}");
    }
    assert!(!out.exists());
    assert_no_temp_files(tmp.path());
}

/// `bin` under an address-space limit of `kb` KiB (`ulimit -v`).
fn address_limited(kb: u64) -> Command {
    let mut c = Command::new("bash");
    c.arg("-c").arg(format!("ulimit -v {kb}; exec \"$0\" \"$@\"")).arg(env!("CARGO_BIN_EXE_cdsmvs-run"));
    c
}

/// A memory limit is found (here `ulimit -v`) and options that cannot fit it are refused before
/// any work, naming the limit.
#[test]
fn options_beyond_the_address_space_limit_are_refused_naming_it() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("o.ply");
    let err =
        fails(address_limited(4_000_000).arg(example()).args(["--size", "4096x4096", "--out"]).arg(&out));
    assert!(err.contains("GiB of memory") && err.contains("ulimit -v"), "{err}");
    assert!(!out.exists());
}

/// Case 3: default options on DTU (1600x1200 photographs) under 1.0 and 1.2 GB of address
/// space. Each run either succeeds with complete outputs or fails with one out-of-memory error
/// (exit status 1, no panic, no abort) leaving no partial or temporary file; at 1.0 GB both
/// backends run out (measured: native at a 113 MiB buffer, ONNX Runtime in its arena).
#[cfg(target_os = "linux")]
#[test]
fn memory_limits_end_in_an_error_or_complete_outputs() {
    let Some(dtu) = common::shared_file("data/dtu_scan24") else { return };
    for backend in ["native", "onnx"] {
        for kb in [1_000_000u64, 1_200_000] {
            let tmp = tempfile::tempdir().unwrap();
            let (out, depth) = (tmp.path().join("o.ply"), tmp.path().join("depth"));
            let mut cmd = address_limited(kb);
            cmd.arg(&dtu)
                .args(["--refs", "0", "--backend", backend, "-q", "--out"])
                .arg(&out)
                .arg("--depth-dir")
                .arg(&depth);
            let o = cmd.output().unwrap();
            let what = format!("{backend} at {kb} KiB");
            // One view fuses no point, which is its own error (issue 34) after the depth map is
            // written: that run got through the estimate within the limit.
            let no_point = String::from_utf8_lossy(&o.stderr).contains("the fused cloud has no point");
            if o.status.success() || no_point {
                assert!(depth.join("00000000.pfm").is_file(), "{what}: depth map missing");
                assert!(o.status.success() == out.is_file(), "{what}: a cloud after an error, or none");
            } else {
                let err = fails(&mut cmd);
                assert!(
                    err.contains("error: out of memory") && err.contains("--lean-memory"),
                    "{what}: {err}"
                );
                assert!(!out.exists(), "{what}: a cloud was written");
                assert!(kb >= 1_000_000, "{what}");
            }
            if kb == 1_000_000 {
                assert!(!o.status.success(), "{what}: ran in 1.0 GB; lower the limit of this test");
            }
            assert_no_temp_files(tmp.path());
        }
    }
}

// ---- 5. a broken ONNX Runtime library -------------------------------------------------------

#[test]
fn truncated_onnxruntime_is_an_error_not_a_signal() {
    let Some(lib) = common::ort_library() else {
        assert!(std::env::var("CI").as_deref() != Ok("true"), "ONNX Runtime is missing under CI=true");
        eprintln!("skipping: ONNX Runtime not found");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(&lib).unwrap();
    let trunc = tmp.path().join("libonnxruntime.so.1.31.1");
    std::fs::write(&trunc, &bytes[..bytes.len() / 2]).unwrap();
    let out = tmp.path().join("o.ply");
    let err = fails(
        bin().arg(example()).args(["--refs", "0"]).arg("--ort-library").arg(&trunc).arg("--out").arg(&out),
    );
    assert!(
        err.contains("libonnxruntime.so.1.31.1: not a usable shared library") && err.contains("truncated"),
        "{err}"
    );
    assert!(!out.exists());
    // The same through ORT_DYLIB_PATH, and through the library's loader itself (this process
    // loads no other ONNX Runtime: the runs above are child processes).
    let err = fails(
        bin().arg(example()).args(["--refs", "0"]).env("ORT_DYLIB_PATH", &trunc).arg("--out").arg(&out),
    );
    assert!(err.contains("not a usable shared library"), "{err}");
    let e = cdsmvs::onnx::runtime::environment(Some(&trunc), 0).unwrap_err().to_string();
    assert!(e.starts_with("ONNX Runtime: ") && e.contains("not a usable shared library"), "{e}");
    // A folder is named as one, with one "ONNX Runtime:" prefix.
    let err = fails(bin().arg(example()).arg("--ort-library").arg(tmp.path()).arg("--out").arg(&out));
    assert!(err.contains("is a folder"), "{err}");
    assert_eq!(err.matches("ONNX Runtime:").count(), 1, "{err}");
    // The real library passes the check.
    cdsmvs::onnx::library_check::check_onnxruntime_library(&lib).unwrap();
}

// ---- 6. --refs 0,0 --------------------------------------------------------------------------

#[test]
fn repeated_refs_are_estimated_once() {
    let tmp = tempfile::tempdir().unwrap();
    let run = |refs: &str, out: &Path| {
        let o = bin()
            .arg(example())
            .args(QUICK)
            .args(["--refs", refs, "--num-consistent", "1", "--out"])
            .arg(out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
        stderr(&o)
    };
    let (once, twice) = (tmp.path().join("once.ply"), tmp.path().join("twice.ply"));
    run("0,1", &once);
    let log = run("0,1,0,1", &twice);
    assert!(log.contains("--refs names view 0 more than once"), "{log}");
    assert_eq!(
        std::fs::read(&once).unwrap(),
        std::fs::read(&twice).unwrap(),
        "a repeated view changed the cloud"
    );
}

// ---- 7. cameras -----------------------------------------------------------------------------

/// A COLMAP text model of the example's first `n` views (no points: frustum ranges), with `fx`
/// of view `bad` replaced.
fn colmap_scene(dir: &Path, n: usize, bad: Option<(usize, &str)>) -> PathBuf {
    let root = dir.join("colmap");
    std::fs::create_dir_all(root.join("images")).unwrap();
    let (mut cams, mut imgs) = (String::new(), String::new());
    for i in 0..n {
        let name = format!("{i:08}");
        std::fs::copy(example().join(format!("images/{name}.jpg")), root.join(format!("images/{name}.jpg")))
            .unwrap();
        let text = std::fs::read_to_string(example().join(format!("cams/{name}_cam.txt"))).unwrap();
        let (cam, _) = cdsmvs::scene::cam_file::parse_cam(&text, Path::new("x")).unwrap();
        let k = cam.k;
        let fx = match bad {
            Some((b, v)) if b == i => v.to_string(),
            _ => k[(0, 0)].to_string(),
        };
        cams.push_str(&format!("{} PINHOLE 640 512 {fx} {} {} {}\n", i + 1, k[(1, 1)], k[(0, 2)], k[(1, 2)]));
        let r: Matrix3<f64> = cam.rotation();
        let q = UnitQuaternion::from_matrix(&r);
        let t = cam.translation();
        imgs.push_str(&format!(
            "{} {} {} {} {} {} {} {} {} {name}.jpg\n\n",
            i + 1,
            q.w,
            q.i,
            q.j,
            q.k,
            t.x,
            t.y,
            t.z,
            i + 1
        ));
    }
    std::fs::write(root.join("cameras.txt"), cams).unwrap();
    std::fs::write(root.join("images.txt"), imgs).unwrap();
    root
}

#[test]
fn colmap_cameras_with_impossible_focal_lengths_are_refused_at_load() {
    let tmp = tempfile::tempdir().unwrap();
    let good = colmap_scene(tmp.path(), 3, None);
    cdsmvs::Scene::open(&good, &Default::default()).unwrap();
    std::fs::remove_dir_all(&good).unwrap();
    for (v, want) in [("nan", "holds NaN"), ("inf", "holds inf"), ("-500", "fx = -500")] {
        let s = colmap_scene(tmp.path(), 3, Some((1, v)));
        let e = cdsmvs::Scene::open(&s, &Default::default()).unwrap_err();
        assert!(matches!(e, cdsmvs::Error::Scene(_)), "{e:?}");
        let msg = e.to_string();
        assert!(
            msg.contains("images.txt: image 2 (00000001.jpg)")
                && msg.contains("cameras.txt")
                && msg.contains(want),
            "{msg}"
        );
        // The run stops before the first depth map.
        let (out, depth) = (tmp.path().join("o.ply"), tmp.path().join("depth"));
        let err = fails(bin().arg(&s).args(QUICK).arg("--out").arg(&out).arg("--depth-dir").arg(&depth));
        assert!(err.contains(want), "{err}");
        assert!(!out.exists() && files(&depth).is_empty());
        std::fs::remove_dir_all(&s).unwrap();
    }
}

/// Rewrites the rotation rows of a cam file with `f(row, col, value)`.
fn edit_rotation(path: &Path, f: impl Fn(usize, usize, f64) -> f64) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    for (r, line) in lines.iter_mut().enumerate().skip(1).take(3) {
        let mut v: Vec<f64> = line.split_whitespace().map(|t| t.parse().unwrap()).collect();
        for (c, x) in v.iter_mut().enumerate().take(3) {
            *x = f(r - 1, c, *x);
        }
        *line = v.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(" ");
    }
    std::fs::write(path, lines.join("\n")).unwrap();
}

#[test]
fn singular_rotation_of_a_source_view_is_refused_and_small_errors_repaired() {
    let tmp = tempfile::tempdir().unwrap();
    let s = scene_copy(tmp.path(), 3);
    let cam = s.join("cams/00000001_cam.txt");
    let original = std::fs::read_to_string(&cam).unwrap();
    // Singular: the third row a copy of the second.
    edit_rotation(&cam, |r, c, x| {
        if r == 2 {
            [0.3095460132100974, 0.26812201652962525, -0.9123003068934163][c]
        } else {
            x
        }
    });
    let out = tmp.path().join("o.ply");
    let err = fails(bin().arg(&s).args(QUICK).args(["--refs", "0", "--out"]).arg(&out));
    assert!(err.contains("00000001_cam.txt:1: the extrinsic rotation is not a rotation"), "{err}");
    assert!(!out.exists());
    // Off by 0.01: repaired with a warning, the scene opens with an orthonormal rotation.
    std::fs::write(&cam, &original).unwrap();
    edit_rotation(&cam, |r, c, x| if (r, c) == (0, 0) { x + 0.01 } else { x });
    let scene = cdsmvs::Scene::open_mvsnet(&s).unwrap();
    let r = scene.views[1].camera.rotation();
    assert!((r.transpose() * r - Matrix3::identity()).abs().max() < 1e-9);
    assert!((r.determinant() - 1.0).abs() < 1e-9);
}

#[test]
fn negative_focal_length_in_a_cam_file_names_the_line() {
    let tmp = tempfile::tempdir().unwrap();
    let s = scene_copy(tmp.path(), 3);
    let cam = s.join("cams/00000002_cam.txt");
    let text = std::fs::read_to_string(&cam).unwrap().replace("617.0521909352368", "-617.0521909352368");
    std::fs::write(&cam, text).unwrap();
    let err = fails(bin().arg(&s).args(QUICK).arg("--out").arg(tmp.path().join("o.ply")));
    assert!(err.contains("00000002_cam.txt:7: the focal lengths are fx = -617.05"), "{err}");
}

// ---- 8. outputs and fusion options checked before the first estimate ------------------------

#[test]
fn unusable_outputs_and_fusion_options_fail_before_any_depth_map() {
    let tmp = tempfile::tempdir().unwrap();
    let depth = tmp.path().join("depth");
    let cases: Vec<(Vec<std::ffi::OsString>, &str)> = vec![
        (vec!["--out".into(), tmp.path().into()], "--out: is a folder"),
        (vec!["--out".into(), "/proc/fused.ply".into()], "--out: files cannot be created in /proc"),
        (vec!["--prob-thresholds".into(), "0.5,0.5".into()], "2 values for 3 stages"),
        (
            vec!["--colmap-workspace".into(), "/proc/ws".into()],
            "--colmap-workspace: files cannot be created in /proc",
        ),
    ];
    for (args, want) in cases {
        if want.contains("/proc") && !Path::new("/proc/self").exists() {
            continue;
        }
        let err = fails(bin().arg(example()).args(QUICK).args(&args).arg("--depth-dir").arg(&depth));
        assert!(err.contains(want), "{args:?}: {err}");
        assert!(files(&depth).is_empty(), "{args:?}: depth maps were computed first");
    }
    assert_no_temp_files(tmp.path());
}

/// `--conv direct` on ONNX Runtime (backend onnx, the device path, a GPU) is refused like
/// `--precision bf16`, before any depth map: it chose the native kernels' convolutions and was
/// accepted and ignored, and recorded in a store as if it had changed the numbers.
#[test]
fn conv_direct_where_the_native_kernels_do_not_run_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let depth = tmp.path().join("depth");
    // The convolution algorithm and the kernels' instruction set are both the native kernels' own.
    let options =
        [(["--conv", "direct"], "conv = direct"), (["--cpu-level", "portable"], "cpu_level = portable")];
    for (option, said) in options {
        for extra in [&["--backend", "onnx"][..], &["--warp", "graph"][..]] {
            let err = fails(
                bin().arg(example()).args(QUICK).args(option).args(extra).arg("--depth-dir").arg(&depth),
            );
            assert!(err.contains(said) && err.contains("--backend native"), "{option:?} {extra:?}: {err}");
            assert!(files(&depth).is_empty(), "{option:?} {extra:?}: depth maps were computed first");
        }
    }
    let err = fails(bin().arg("estimate").arg(example()).arg("--work").arg(tmp.path().join("w")).args([
        "--backend",
        "onnx",
        "--conv",
        "direct",
    ]));
    assert!(err.contains("conv = direct"), "{err}");
}

// ---- 9. full disks and killed runs ----------------------------------------------------------

/// `bin` under a per-file size limit of `kb` KiB (RLIMIT_FSIZE), with SIGXFSZ ignored so a write
/// past it fails with EFBIG as on a full disk.
fn limited(kb: u32) -> Command {
    let mut c = Command::new("bash");
    c.arg("-c")
        .arg(format!("trap '' XFSZ; ulimit -f {kb}; exec \"$0\" \"$@\""))
        .arg(env!("CARGO_BIN_EXE_cdsmvs-run"));
    c
}

#[test]
fn full_disk_under_colmap_workspace_leaves_no_partial_file() {
    let tmp = tempfile::tempdir().unwrap();
    let (out, ws) = (tmp.path().join("o.ply"), tmp.path().join("ws"));
    // The cloud (under 1 KiB here) fits; the workspace's images (about 120 KiB each) do not.
    let err = fails(
        limited(64)
            .arg(example())
            .args(QUICK)
            .args(["--refs", "0,1,2", "--out"])
            .arg(&out)
            .arg("--colmap-workspace")
            .arg(&ws),
    );
    // The first file past the limit (a depth map or an image) is named.
    assert!(err.contains("ws/stereo/") || err.contains("ws/images/"), "{err}");
    assert!(err.contains("File too large"), "{err}");
    assert_no_temp_files(&ws);
    // Files written before the failure are whole; the one that failed is not there at all.
    for f in files(&ws.join("images")) {
        assert!(image::open(&f).is_ok(), "partial image {}", f.display());
    }
    let failed = err.split_whitespace().find(|w| w.contains("/ws/")).map(|w| w.trim_end_matches(':'));
    let failed = PathBuf::from(failed.expect("the error names the file"));
    assert!(!failed.exists(), "{} was left behind", failed.display());
}

#[test]
fn full_disk_under_depth_dir_stops_the_run_without_a_cloud() {
    let tmp = tempfile::tempdir().unwrap();
    let (out, depth) = (tmp.path().join("o.ply"), tmp.path().join("depth"));
    // Each PFM (320 KiB) is past the limit: the writer thread fails mid-run.
    let err = fails(
        limited(100)
            .arg(example())
            .args(QUICK)
            .args(["--refs", "0,1,2", "--out"])
            .arg(&out)
            .arg("--depth-dir")
            .arg(&depth),
    );
    assert!(
        err.contains("writing depth maps") && err.contains("0.pfm") && err.contains("File too large"),
        "{err}"
    );
    assert_eq!(err.matches("os error").count(), 1, "{err}");
    assert!(!out.exists());
    assert_no_temp_files(&depth);
}

#[test]
fn temp_files_of_killed_runs_are_removed_at_start() {
    let tmp = tempfile::tempdir().unwrap();
    let (out, depth, ws) = (tmp.path().join("o.ply"), tmp.path().join("depth"), tmp.path().join("ws"));
    std::fs::create_dir_all(&depth).unwrap();
    std::fs::create_dir_all(ws.join("stereo/depth_maps")).unwrap();
    // Names a SIGKILLed writer leaves (pid far above pid_max), and a file that only looks alike.
    let stale = [
        depth.join(".2.png.tmp.999999999.3"),
        ws.join("stereo/depth_maps/.0.png.geometric.bin.tmp.999999999.0"),
        tmp.path().join(".o.ply.tmp.999999999.1"),
    ];
    for p in &stale {
        std::fs::write(p, b"partial").unwrap();
    }
    let keep = depth.join("notes.tmp.txt");
    std::fs::write(&keep, b"mine").unwrap();
    let o = bin()
        .arg(example())
        .args(QUICK)
        .args(["--refs", "0,1,2", "--out"])
        .arg(&out)
        .arg("--depth-dir")
        .arg(&depth)
        .arg("--colmap-workspace")
        .arg(&ws)
        .output()
        .unwrap();
    let log = stderr(&o);
    assert!(o.status.success(), "{log}");
    for p in &stale {
        assert!(!p.exists(), "{} is still there", p.display());
        assert!(
            log.contains(&*p.file_name().unwrap().to_string_lossy()),
            "no note of {}:\n{log}",
            p.display()
        );
    }
    assert!(keep.exists());
    assert!(out.exists() && depth.join("00000002.png").exists());
}

// ---- 10. messages ---------------------------------------------------------------------------

#[test]
fn os_errors_are_printed_once() {
    // An output that is a folder: renaming the written depth map over it fails with EISDIR.
    let tmp = tempfile::tempdir().unwrap();
    let (out, depth) = (tmp.path().join("o.ply"), tmp.path().join("depth"));
    std::fs::create_dir_all(depth.join("00000000.pfm")).unwrap();
    let err = fails(
        bin()
            .arg(example())
            .args(QUICK)
            .args(["--refs", "0,1", "--out"])
            .arg(&out)
            .arg("--depth-dir")
            .arg(&depth),
    );
    assert!(err.contains("depth/00000000.pfm: Is a directory (os error 21)"), "{err}");
    assert_eq!(err.matches("os error 21").count(), 1, "{err}");
    assert!(!out.exists());
    assert_no_temp_files(&depth);
}

#[test]
fn cam_files_with_a_byte_order_mark_are_read() {
    let tmp = tempfile::tempdir().unwrap();
    let s = scene_copy(tmp.path(), 3);
    let plain = cdsmvs::Scene::open_mvsnet(&s).unwrap();
    for i in 0..3 {
        let cam = s.join(format!("cams/{i:08}_cam.txt"));
        let mut bytes = b"\xEF\xBB\xBF".to_vec();
        bytes.extend(std::fs::read(&cam).unwrap());
        std::fs::write(&cam, bytes).unwrap();
    }
    let bom = cdsmvs::Scene::open_mvsnet(&s).unwrap();
    for (a, b) in plain.views.iter().zip(&bom.views) {
        assert_eq!(a.camera, b.camera);
        assert_eq!(a.depth, b.depth);
    }
    // And the whole run works.
    let out = tmp.path().join("o.ply");
    let o = bin()
        .arg(&s)
        .args(QUICK)
        .args(["--refs", "0,1", "--num-consistent", "1", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(out.exists());
}
