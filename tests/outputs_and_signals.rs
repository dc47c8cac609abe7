//! Through `cdsmvs-run`: outputs that are inputs are refused before any work, naming both paths;
//! a `fuse` stopped by SIGTERM or SIGINT leaves no temporary file and no partial cloud.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const QUICK: [&str; 6] = ["--size", "128x128", "--views", "3", "--threads", "1"];

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"))
}

fn example() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("examples/synthetic")
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Fails with one error line naming `out` and `input`; returns stderr.
fn refused(cmd: &mut Command, out: &Path, input: &Path) -> String {
    let o = cmd.output().unwrap();
    let err = stderr(&o);
    assert!(!o.status.success(), "expected a refusal:\n{err}");
    assert_eq!(err.lines().filter(|l| l.starts_with("error:")).count(), 1, "{err}");
    assert!(err.contains(&out.display().to_string()) && err.contains(&input.display().to_string()), "{err}");
    assert!(err.contains("overwrite the input") || err.contains("holds the input"), "{err}");
    err
}

fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((p.clone(), std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

fn estimate(scene: &Path, work: &Path) {
    let o = bin().arg("estimate").arg(scene).arg("--work").arg(work).args(QUICK).arg("-q").output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn outputs_that_are_inputs_are_refused_before_any_work() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("scene");
    copy_dir(&example(), &scene);
    let work = tmp.path().join("work");
    estimate(&scene, &work);
    let before = (snapshot(&scene), snapshot(&work));

    // The one-shot run's --out over an input image, a cam file, pair.txt.
    let image = scene.join("images/00000000.jpg");
    for input in [image.clone(), scene.join("cams/00000003_cam.txt"), scene.join("pair.txt")] {
        refused(bin().arg(&scene).args(QUICK).arg("--out").arg(&input), &input, &input);
    }
    // --depth-dir into the images of a scene whose depth maps would be named like its images.
    let png_scene = tmp.path().join("png");
    copy_dir(&example(), &png_scene);
    for i in 0..7 {
        let jpg = png_scene.join(format!("images/{i:08}.jpg"));
        image::open(&jpg).unwrap().save(jpg.with_extension("png")).unwrap();
        std::fs::remove_file(jpg).unwrap();
    }
    let png_before = snapshot(&png_scene);
    let e = bin()
        .arg(&png_scene)
        .args(QUICK)
        .arg("--out")
        .arg(tmp.path().join("f.ply"))
        .arg("--depth-dir")
        .arg(png_scene.join("images"))
        .output()
        .unwrap();
    let err = stderr(&e);
    assert!(
        !e.status.success() && err.contains("--depth-dir") && err.contains("overwrite the input"),
        "{err}"
    );
    assert_eq!(snapshot(&png_scene), png_before, "no input changed");
    // A COLMAP workspace over the scene.
    let o = bin()
        .arg(&scene)
        .args(QUICK)
        .arg("--out")
        .arg(tmp.path().join("g.ply"))
        .arg("--colmap-workspace")
        .arg(&scene)
        .output()
        .unwrap();
    assert!(!o.status.success() && stderr(&o).contains("holds the input"), "{}", stderr(&o));

    // fuse --out over the store's own files, or the scene's.
    for input in
        [work.join("store.json"), work.join("depth/00000000.pfm"), work.join("records/00000001.json")]
    {
        let mut c = bin();
        c.arg("fuse").arg(&scene).arg("--work").arg(&work).arg("--out").arg(&input);
        refused(&mut c, &input, &input);
    }
    let mut c = bin();
    c.arg("fuse").arg(&scene).arg("--work").arg(&work).arg("--out").arg(&image);
    refused(&mut c, &image, &image);
    assert!(before == (snapshot(&scene), snapshot(&work)), "an input or a store file changed");
    // Beside the store and the scene is fine.
    let o = bin()
        .arg("fuse")
        .arg(&scene)
        .arg("--work")
        .arg(&work)
        .arg("--out")
        .arg(work.join("fused.ply"))
        .args(["--disp-thresh", "0.5", "-q"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
}

/// Temporary files (the crate's `.NAME.tmp.PID.N`) in `dir`.
fn temps(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| {
            let n = e.ok()?.file_name().to_string_lossy().into_owned();
            cdsmvs::io::atomic::temp_owner(&n).map(|_| n)
        })
        .collect()
}

#[test]
fn fuse_stopped_by_sigterm_or_sigint_leaves_no_temporary_file() {
    let tmp = tempfile::tempdir().unwrap();
    let work = tmp.path().join("work");
    let o = bin()
        .arg("estimate")
        .arg(example())
        .arg("--work")
        .arg(&work)
        .args(["--size", "320x256", "--views", "3", "--threads", "1", "-q"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let outdir = tmp.path().join("out");
    std::fs::create_dir_all(&outdir).unwrap();
    for (signal, code) in [("TERM", 143), ("INT", 130)] {
        let out = outdir.join(format!("{signal}.ply"));
        // The smallest cache: views are loaded again and again, so fusion runs a while with its
        // PLY body being written.
        let mut child = bin()
            .arg("fuse")
            .arg(example())
            .arg("--work")
            .arg(&work)
            .arg("--out")
            .arg(&out)
            .args(["--disp-thresh", "0.5", "--threads", "1", "--max-memory", "1", "--neighbours", "6"])
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let t = Instant::now();
        let mut seen = false;
        while t.elapsed() < Duration::from_secs(60) {
            if !temps(&outdir).is_empty() {
                seen = true;
                break;
            }
            if child.try_wait().unwrap().is_some() {
                break;
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        assert!(seen, "fuse finished before its body file was seen");
        let pid = child.id().to_string();
        assert!(Command::new("kill").args([&format!("-{signal}"), &pid]).status().unwrap().success());
        let o = child.wait_with_output().unwrap();
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(code), "SIG{signal}: {err}");
        assert!(err.contains(&format!("stopped by SIG{signal}")), "{err}");
        assert_eq!(temps(&outdir), Vec::<String>::new(), "SIG{signal} left temporary files");
        assert!(!out.exists(), "no partial cloud");
    }
}
