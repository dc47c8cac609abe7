//! Issue 34, items 1-3 on the command line: outputs never destroy inputs or each other, and no
//! run ends in a silent empty result. Each case runs the real binary and ends in a named error
//! (non-zero exit, one `error:` line, no panic) before any work, with nothing written.

use std::path::{Path, PathBuf};

#[path = "common/cli.rs"]
mod cli;
use cli::{bin, fails, files, ok};

fn scene_copy(dir: &Path) -> PathBuf {
    cli::scene_copy(dir, 3)
}

/// The quick options every run here uses (three views, small images, one thread).
const QUICK: [&str; 8] = ["--size", "320x256", "--views", "3", "--refs", "0,1,2", "--threads", "1"];

/// Masks for the copied views, every pixel set to `value` (0: masked).
fn write_masks(scene: &Path, value: u8) -> PathBuf {
    let dir = scene.join("masks");
    std::fs::create_dir_all(&dir).unwrap();
    for i in 0..3 {
        let img = image::open(scene.join(format!("images/{i:08}.jpg"))).unwrap();
        let m = image::GrayImage::from_pixel(img.width(), img.height(), image::Luma([value]));
        m.save(dir.join(format!("{i:08}.png"))).unwrap();
    }
    dir
}

#[test]
fn outputs_that_write_each_others_files_are_refused_before_any_work() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let scene = scene_copy(t);
    let o = |p: &str| t.join(p);
    // The output folders exist (the output files' folders must).
    for d in ["X", "ws", "d"] {
        std::fs::create_dir_all(o(d)).unwrap();
    }
    let cases: Vec<(Vec<&str>, Vec<PathBuf>)> = vec![
        // The case: the cloud was lost to the sparse model's cameras.bin, and reported written.
        (vec!["--out", "X/cameras.bin", "--sparse-out", "X"], vec![o("X/cameras.bin")]),
        (vec!["--out", "ws/fused.ply", "--colmap-workspace", "ws"], vec![o("ws/fused.ply")]),
        (vec!["--out", "d/00000000.png", "--depth-dir", "d"], vec![o("d/00000000.png")]),
        (vec!["--out", "same", "--depth-dir", "same"], vec![o("same")]),
        (vec!["--colmap-workspace", "ws", "--sparse-out", "ws/sparse"], vec![o("ws/sparse")]),
        (vec!["--depth-dir", "ws/images", "--colmap-workspace", "ws"], vec![o("ws/images")]),
    ];
    let scene_files = files(&scene);
    for (args, made) in cases {
        let mut cmd = bin();
        cmd.current_dir(t).arg(&scene).args(QUICK);
        if !args.contains(&"--out") {
            cmd.args(["--out", "fused.ply"]);
        }
        let err = fails(cmd.args(&args));
        let options: Vec<&&str> = args.iter().filter(|a| a.starts_with("--")).collect();
        for opt in &options {
            assert!(err.contains(**opt), "{args:?}: the error names {opt}:\n{err}");
        }
        assert!(err.contains("give each output its own"), "{args:?}:\n{err}");
        for p in made.iter().chain([&o("fused.ply")]) {
            assert!(!p.exists(), "{args:?}: {} was written", p.display());
        }
        let written: Vec<PathBuf> = files(t).into_iter().filter(|f| !scene_files.contains(f)).collect();
        assert!(written.is_empty(), "{args:?}: written {written:?}");
    }
    // Outputs apart from each other still run.
    ok(bin().current_dir(t).arg(&scene).args(QUICK).args([
        "-q",
        "--out",
        "ws_cloud.ply",
        "--sparse-out",
        "sparse",
    ]));
    assert!(o("ws_cloud.ply").is_file() && o("sparse/cameras.bin").is_file());
}

#[test]
fn output_folders_in_the_scenes_image_or_mask_folder_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = scene_copy(tmp.path());
    let masks = write_masks(&scene, 255);
    let before = files(&scene);
    let out = tmp.path().join("fused.ply");
    for (option, dir) in [
        ("--depth-dir", scene.join("images")),
        ("--depth-dir", masks.clone()),
        ("--sparse-out", scene.join("images/.")),
        ("--colmap-workspace", masks.clone()),
    ] {
        let err = fails(bin().arg(&scene).args(QUICK).arg("--out").arg(&out).arg(option).arg(&dir));
        let named = ["folder of images or masks", "holds the input", "overwrite the input"]
            .iter()
            .any(|m| err.contains(m));
        assert!(err.contains(option) && named, "{option}:\n{err}");
    }
    let err = fails(bin().arg("estimate").arg(&scene).args(QUICK).arg("--work").arg(scene.join("images")));
    assert!(err.contains("--work") && err.contains("folder of images or masks"), "{err}");
    assert_eq!(files(&scene), before, "nothing written into the scene");
    assert!(!out.exists());
    // A folder of its own inside the scene is fine.
    ok(bin()
        .arg(&scene)
        .args(QUICK)
        .arg("-q")
        .arg("--out")
        .arg(&out)
        .arg("--depth-dir")
        .arg(scene.join("depth")));
    assert!(scene.join("depth/00000000.pfm").is_file());
}

#[test]
fn a_run_that_fuses_no_point_fails_saying_why_also_quiet() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = scene_copy(tmp.path());
    write_masks(&scene, 0);
    let out = tmp.path().join("fused.ply");
    for quiet in [false, true] {
        let mut cmd = bin();
        cmd.arg(&scene).args(QUICK).arg("--out").arg(&out);
        if quiet {
            cmd.arg("-q");
        }
        let err = fails(&mut cmd);
        assert!(err.contains("no point") && err.contains("masked"), "{err}");
        assert!(!out.exists(), "no empty cloud is written");
    }
    // The store's fuse says so too, streaming or in memory, and leaves no file.
    let work = tmp.path().join("work");
    ok(bin().arg("estimate").arg(&scene).args(QUICK).arg("-q").arg("--work").arg(&work));
    for extra in [&[][..], &["--all-views"][..]] {
        let err =
            fails(bin().arg("fuse").arg(&scene).arg("--work").arg(&work).arg("--out").arg(&out).args(extra));
        assert!(err.contains("no point") && err.contains("masked"), "{extra:?}: {err}");
        assert!(!out.exists(), "{extra:?}: no empty cloud");
        let left: Vec<PathBuf> = files(tmp.path())
            .into_iter()
            .filter(|p| p.file_name().unwrap().to_string_lossy().contains(".tmp."))
            .collect();
        assert!(left.is_empty(), "temporary files left: {left:?}");
    }
    // Views that agree on nothing: depths are there, nothing is confirmed.
    std::fs::remove_dir_all(scene.join("masks")).unwrap();
    let err = fails(bin().arg(&scene).args(QUICK).args(["--disp-thresh", "1e-9"]).arg("--out").arg(&out));
    assert!(err.contains("no point") && err.contains("confirmed"), "{err}");
}

#[test]
fn a_mask_folder_that_is_the_image_folder_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = scene_copy(tmp.path());
    let err = fails(bin().arg(&scene).args(QUICK).arg("--masks").arg(scene.join("images/")));
    assert!(err.contains("--masks") && err.contains("image folder"), "{err}");
    // PNG images whose masks would be the images themselves.
    let png = tmp.path().join("png");
    std::fs::create_dir_all(png.join("images")).unwrap();
    std::fs::create_dir_all(png.join("cams")).unwrap();
    for i in 0..3 {
        let n = format!("{i:08}");
        image::open(scene.join(format!("images/{n}.jpg")))
            .unwrap()
            .save(png.join(format!("images/{n}.png")))
            .unwrap();
        std::fs::copy(scene.join(format!("cams/{n}_cam.txt")), png.join(format!("cams/{n}_cam.txt")))
            .unwrap();
    }
    let link = tmp.path().join("masks_link");
    std::os::unix::fs::symlink(png.join("images"), &link).unwrap();
    let err = fails(bin().arg(&png).args(QUICK).arg("--masks").arg(&link));
    assert!(err.contains("image folder"), "{err}");
}

#[test]
fn a_mask_that_is_there_but_unreadable_is_named_as_such() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = scene_copy(tmp.path());
    let masks = write_masks(&scene, 255);
    let m0 = masks.join("00000000.png");
    std::fs::remove_file(&m0).unwrap();
    let cases: [(&str, &dyn Fn()); 3] = [
        ("dangling", &|| std::os::unix::fs::symlink(tmp.path().join("nothing.png"), &m0).unwrap()),
        ("loop", &|| std::os::unix::fs::symlink(&m0, &m0).unwrap()),
        ("folder", &|| std::fs::create_dir(&m0).unwrap()),
    ];
    for (what, make) in cases {
        // Every mask of the scene unreadable (no mask would match) and one of three.
        for all in [false, true] {
            for i in 1..3 {
                let p = masks.join(format!("{i:08}.png"));
                let _ = std::fs::remove_file(&p);
                if !all {
                    let (w, h) = image::image_dimensions(scene.join(format!("images/{i:08}.jpg"))).unwrap();
                    image::GrayImage::from_pixel(w, h, image::Luma([255])).save(&p).unwrap();
                }
            }
            make();
            let err = fails(bin().arg(&scene).args(QUICK));
            assert!(err.contains("00000000.png"), "{what}: {err}");
            assert!(!err.contains("no mask matches"), "{what}: {err}");
            let named = match what {
                "folder" => "is a folder",
                _ => "symbolic link that cannot be followed",
            };
            assert!(err.contains(named), "{what}: {err}");
            if m0.is_dir() {
                std::fs::remove_dir(&m0).unwrap();
            } else {
                std::fs::remove_file(&m0).unwrap();
            }
        }
    }
}
