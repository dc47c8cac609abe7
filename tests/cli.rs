//! `cdsmvs-run` end to end on the bundled example scene, and its answers to bad input:
//! a non-zero exit and one line naming the problem, never a panic.

#[path = "common/cli.rs"]
mod cli;

use cli::{bin, example, fails, scene_copy, stderr};
use std::path::PathBuf;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn example_scene_produces_cloud_and_depth_maps() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("fused.ply");
    let depth = tmp.path().join("depth");
    let o = bin()
        .arg(example())
        .args(["--size", "320x256", "--refs", "0,1,2,3", "--views", "4", "-q"])
        .arg("--out")
        .arg(&out)
        .arg("--depth-dir")
        .arg(&depth)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let ply = cdsmvs::io::ply::read_ply(&out).unwrap();
    assert!(!ply.points.is_empty(), "no fused points");
    assert!(ply.normals.is_some() && ply.colors.is_some());
    for name in ["00000000", "00000001", "00000002", "00000003"] {
        for ext in ["pfm", "exr", "png"] {
            let p = depth.join(format!("{name}.{ext}"));
            assert!(p.is_file(), "{} missing", p.display());
        }
        let d = cdsmvs::io::depth_maps::read_pfm(&depth.join(format!("{name}.pfm"))).unwrap();
        assert_eq!(d.dim(), (256, 320));
        assert!(d.iter().all(|v| v.is_finite()));
    }
    // atomic writes leave no temporary files behind
    let leftovers: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .chain(std::fs::read_dir(&depth).unwrap())
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains("tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

#[test]
fn missing_scene_is_named() {
    let err = fails(bin().arg("/nonexistent/scene").args(["--out", "/tmp/x.ply"]));
    assert!(err.contains("/nonexistent/scene"), "{err}");
}

#[test]
fn bad_cam_file_names_file_and_line() {
    let tmp = tempfile::tempdir().unwrap();
    let s = scene_copy(tmp.path(), 3);
    let cam = s.join("cams/00000001_cam.txt");
    let text = std::fs::read_to_string(&cam).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    lines[2] = "0.1 0.2 nonsense 0.4".into();
    std::fs::write(&cam, lines.join("\n")).unwrap();
    let err = fails(bin().arg(&s).arg("--out").arg(tmp.path().join("o.ply")));
    assert!(err.contains("00000001_cam.txt:3"), "{err}");
}

#[test]
fn missing_image_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let s = scene_copy(tmp.path(), 3);
    std::fs::remove_file(s.join("images/00000002.jpg")).unwrap();
    let err = fails(bin().arg(&s).arg("--out").arg(tmp.path().join("o.ply")));
    assert!(err.contains("00000002"), "{err}");
}

#[test]
fn corrupt_image_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let s = scene_copy(tmp.path(), 3);
    let img = s.join("images/00000001.jpg");
    let bytes = std::fs::read(&img).unwrap();
    std::fs::write(&img, &bytes[..bytes.len() / 3]).unwrap();
    let err = fails(bin().arg(&s).args(["--size", "320x256"]).arg("--out").arg(tmp.path().join("o.ply")));
    assert!(err.contains("00000001.jpg"), "{err}");
}

#[test]
fn sixteen_bit_png_is_converted() {
    let tmp = tempfile::tempdir().unwrap();
    let s = scene_copy(tmp.path(), 3);
    let jpg = s.join("images/00000000.jpg");
    let img = image::open(&jpg).unwrap().into_rgb16();
    std::fs::remove_file(&jpg).unwrap();
    img.save(s.join("images/00000000.png")).unwrap();
    let o = bin()
        .arg(&s)
        .args(["--size", "320x256", "--refs", "0,1", "--views", "3", "--num-consistent", "1", "-q"])
        .arg("--out")
        .arg(tmp.path().join("o.ply"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("16-bit"), "{}", stderr(&o));
}

#[test]
fn bad_options_are_explained() {
    let err = fails(bin().arg(example()).args(["--size", "100x100"]));
    assert!(err.contains("multiples of 64"), "{err}");
    let err = fails(bin().arg(example()).args(["--ndepths", "48,30,8"]));
    assert!(err.contains("multiple of 8"), "{err}");
    let err = fails(bin().arg(example()).args(["--views", "1"]));
    assert!(err.contains("views"), "{err}");
    let err = fails(bin().arg(example()).args(["--prob-thresholds", "abc"]));
    assert!(err.contains("prob"), "{err}");
    let err = fails(bin().arg(example()).args(["--out", "/nonexistent/dir/x.ply"]));
    assert!(err.contains("/nonexistent/dir"), "{err}");
    let err = fails(bin().arg(example()).args(["--temperature", "0.5"]));
    assert!(err.contains("temperature"), "{err}");
}

#[test]
fn missing_or_tampered_models_are_reported() {
    let tmp = tempfile::tempdir().unwrap();
    let err = fails(bin().arg(example()).arg("--models").arg(tmp.path()));
    assert!(err.contains("manifest.json"), "{err}");

    let models = tmp.path().join("models");
    std::fs::create_dir_all(&models).unwrap();
    for e in std::fs::read_dir(repo().join("models")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), models.join(e.file_name())).unwrap();
    }
    let mut bytes = std::fs::read(models.join("refine_res.onnx")).unwrap();
    let n = bytes.len();
    bytes[n - 10] ^= 0x55;
    std::fs::write(models.join("refine_res.onnx"), bytes).unwrap();
    let err = fails(bin().arg(example()).arg("--models").arg(&models));
    assert!(err.contains("refine_res.onnx") && err.contains("checksum"), "{err}");

    std::fs::remove_file(models.join("stage2_cost_rest.onnx")).unwrap();
    let err = fails(bin().arg(example()).arg("--models").arg(&models));
    assert!(err.contains("stage2_cost_rest.onnx"), "{err}");
}

#[test]
fn missing_onnxruntime_says_how_to_fix() {
    let err = fails(
        bin().arg(example()).args(["--refs", "0"]).env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so"),
    );
    assert!(err.contains("pip install onnxruntime==1.31.1"), "{err}");
}

#[test]
fn unwritable_depth_dir_fails_without_a_cloud() {
    // Depth maps are written by a second thread: its error must still stop the run.
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("a_file");
    std::fs::write(&file, b"x").unwrap();
    let out = tmp.path().join("fused.ply");
    let err = fails(
        bin()
            .arg(example())
            .args(["--size", "320x256", "--refs", "0,1,2", "--views", "3", "-q", "--out"])
            .arg(&out)
            .arg("--depth-dir")
            .arg(file.join("sub")),
    );
    // Checked before the first estimate (tests/reliability.rs covers a writer failing mid-run).
    assert!(err.contains("--depth-dir") && err.contains("a_file is not a folder"), "{err}");
    assert!(!out.exists(), "a cloud was written although the depth maps were not");
}
