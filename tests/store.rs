//! The depth store end to end through `cdsmvs-run estimate` / `fuse`: equality with the one-shot
//! run, resume after real SIGKILLs, shards, two concurrent writers, stale records, bad input.
//!
//! Every run uses `--threads 1` and the bundled example scene at 320x256 with 3 views a depth map.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

const SIZE: [&str; 6] = ["--size", "320x256", "--views", "3", "--threads", "1"];
const FUSE: [&str; 2] = ["--disp-thresh", "0.5"];

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"))
}

fn example() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("examples/synthetic")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn ok(cmd: &mut Command) -> String {
    let o = cmd.output().expect("run cdsmvs-run");
    assert!(o.status.success(), "failed:\n{}", stderr(&o));
    stderr(&o)
}

/// Runs the binary, which must fail with one error line and no panic; returns stderr.
fn fails(cmd: &mut Command) -> String {
    let o = cmd.output().expect("run cdsmvs-run");
    let err = stderr(&o);
    assert!(!o.status.success(), "expected failure, got success:\n{err}");
    assert!(!err.contains("panicked"), "panic:\n{err}");
    assert_eq!(err.lines().filter(|l| l.starts_with("error:")).count(), 1, "one error line:\n{err}");
    err
}

fn estimate(scene: &Path, work: &Path) -> Command {
    let mut c = bin();
    c.arg("estimate").arg(scene).arg("--work").arg(work).args(SIZE);
    c
}

fn fuse(scene: &Path, work: &Path, out: &Path) -> Command {
    let mut c = bin();
    c.arg("fuse").arg(scene).arg("--work").arg(work).arg("--out").arg(out).args(FUSE).args([
        "--threads",
        "1",
        "-q",
    ]);
    c
}

/// The number before `what` in an estimate summary line ("3 skipped").
fn count(text: &str, what: &str) -> usize {
    let line = text.lines().find(|l| l.contains("skipped (record matches)")).expect("summary line");
    let i = line.find(what).unwrap_or_else(|| panic!("{what:?} in {line}"));
    let num: String = line[..i].trim_end().chars().rev().take_while(|c| c.is_ascii_digit()).collect();
    num.chars().rev().collect::<String>().parse().unwrap()
}

/// Every file of a store except the lock files, by relative path.
fn store_files(root: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    for sub in ["", "depth", "records"] {
        for e in std::fs::read_dir(root.join(sub)).unwrap() {
            let e = e.unwrap();
            if e.file_type().unwrap().is_file() {
                let rel = Path::new(sub).join(e.file_name()).to_string_lossy().into_owned();
                out.insert(rel, std::fs::read(e.path()).unwrap());
            }
        }
    }
    out
}

fn assert_same_store(a: &Path, b: &Path) {
    let (fa, fb) = (store_files(a), store_files(b));
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>(), "file lists differ");
    for (k, v) in &fa {
        assert!(v == &fb[k], "{k} differs");
    }
}

/// An uninterrupted store of the example scene and its PLY, made once per test binary.
fn reference() -> &'static (PathBuf, PathBuf) {
    static REF: std::sync::OnceLock<(tempfile::TempDir, PathBuf, PathBuf)> = std::sync::OnceLock::new();
    let r = REF.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let work = tmp.path().join("ref");
        let out = tmp.path().join("ref.ply");
        let e = ok(&mut estimate(&example(), &work));
        assert_eq!(count(&e, "estimated"), 7, "{e}");
        ok(&mut fuse(&example(), &work, &out));
        (tmp, work, out)
    });
    // Leak-free enough: the TempDir lives as long as the test binary.
    Box::leak(Box::new((r.1.clone(), r.2.clone())))
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dest = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dest);
        } else {
            std::fs::copy(e.path(), dest).unwrap();
        }
    }
}

fn records(work: &Path) -> usize {
    std::fs::read_dir(work.join("records")).map_or(0, |d| {
        d.filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().ends_with(".json")).count()
    })
}

/// Wait until `work` has at least `n` records (or `child` exits), then SIGKILL `child`.
fn kill_after_records(mut child: Child, work: &Path, n: usize) -> usize {
    let start = Instant::now();
    while records(work) < n {
        if child.try_wait().unwrap().is_some() {
            panic!("the run finished before {n} records were written");
        }
        assert!(start.elapsed() < Duration::from_secs(120), "no progress");
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    records(work)
}

#[test]
fn estimate_then_fuse_all_views_equals_the_one_shot_run() {
    let (work, _) = reference();
    let tmp = tempfile::tempdir().unwrap();
    let one = tmp.path().join("one.ply");
    let depth = tmp.path().join("depth");
    ok(bin()
        .arg(example())
        .args(SIZE)
        .args(FUSE)
        .arg("-q")
        .arg("--out")
        .arg(&one)
        .arg("--depth-dir")
        .arg(&depth));
    let two = tmp.path().join("two.ply");
    ok(fuse(&example(), work, &two).arg("--all-views"));
    assert!(std::fs::read(&one).unwrap() == std::fs::read(&two).unwrap(), "PLYs differ");
    // The store and --depth-dir name depth maps by the image's stem, and hold the same depth.
    for i in 0..7 {
        let stem = format!("{i:08}");
        let a = std::fs::read(depth.join(format!("{stem}.pfm"))).unwrap();
        let b = std::fs::read(work.join(format!("depth/{stem}.pfm"))).unwrap();
        assert!(a == b, "{stem}.pfm differs");
    }
    // The default fusion (K neighbours, streamed) makes a cloud too.
    let k = tmp.path().join("k.ply");
    ok(fuse(&example(), work, &k).args(["--neighbours", "3", "--max-memory", "1M"]));
    let n = cdsmvs::io::ply::read_ply(&k).unwrap().points.len();
    assert!(n > 1000, "{n} points");
}

#[test]
fn sigkill_at_several_points_then_resume_gives_the_same_store_and_cloud() {
    let (ref_work, ref_ply) = reference();
    let tmp = tempfile::tempdir().unwrap();
    let work = tmp.path().join("w");
    // Kill 1: while the first views load (before any record); kill 2: after the 2nd record;
    // kill 3: after the 5th, each on a restart of the previous run.
    let early = estimate(&example(), &work).stderr(Stdio::null()).spawn().unwrap();
    std::thread::sleep(Duration::from_millis(150));
    let mut early = early;
    early.kill().unwrap();
    early.wait().unwrap();
    for n in [2, 5] {
        let child = estimate(&example(), &work).stderr(Stdio::null()).spawn().unwrap();
        let have = kill_after_records(child, &work, n);
        assert!(have < 7, "killed too late ({have} records)");
    }
    let have = records(&work);
    let e = ok(&mut estimate(&example(), &work));
    assert_eq!(count(&e, "skipped"), have, "{e}");
    assert_eq!(count(&e, "estimated"), 7 - have, "{e}");
    assert_same_store(ref_work, &work);
    let out = tmp.path().join("resumed.ply");
    ok(&mut fuse(&example(), &work, &out));
    assert!(std::fs::read(&out).unwrap() == std::fs::read(ref_ply).unwrap(), "PLYs differ");
}

#[test]
fn two_concurrent_writers_and_shards_build_the_same_store() {
    let (ref_work, _) = reference();
    let tmp = tempfile::tempdir().unwrap();
    // Two processes on one store, no shards: every view is estimated exactly once.
    let work = tmp.path().join("both");
    let a = estimate(&example(), &work).stderr(Stdio::piped()).spawn().unwrap();
    let b = estimate(&example(), &work).stderr(Stdio::piped()).spawn().unwrap();
    let (a, b) = (a.wait_with_output().unwrap(), b.wait_with_output().unwrap());
    assert!(a.status.success() && b.status.success(), "{}\n{}", stderr(&a), stderr(&b));
    let (ea, eb) = (stderr(&a), stderr(&b));
    assert_eq!(count(&ea, "estimated") + count(&eb, "estimated"), 7, "{ea}\n{eb}");
    assert_same_store(ref_work, &work);

    // Two shards at once on another store.
    let work = tmp.path().join("shards");
    let s: Vec<Child> = (0..2)
        .map(|k| {
            estimate(&example(), &work)
                .args(["--shard", &format!("{k}/2")])
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let outs: Vec<Output> = s.into_iter().map(|c| c.wait_with_output().unwrap()).collect();
    for o in &outs {
        assert!(o.status.success(), "{}", stderr(o));
    }
    assert_eq!(count(&stderr(&outs[0]), "estimated"), 4, "shard 0/2 has views 0, 2, 4, 6");
    assert_eq!(count(&stderr(&outs[1]), "estimated"), 3);
    assert_same_store(ref_work, &work);

    let err = fails(estimate(&example(), &work).args(["--shard", "3/2"]));
    assert!(err.contains("--shard") && err.contains("3/2") && err.contains("0 to 1"), "{err}");
}

#[test]
fn stale_views_are_recomputed_and_bad_stores_are_named() {
    let (ref_work, _) = reference();
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("scene");
    copy_dir(&example(), &scene);
    let work = tmp.path().join("w");
    copy_dir(ref_work, &work);
    // The store does not depend on where the scene lies.
    let e = ok(&mut estimate(&scene, &work));
    assert_eq!(count(&e, "skipped"), 7, "{e}");

    // One image byte more (after the JPEG's end: it decodes the same): view 3 and the views that
    // use it as a source are recomputed, the rest skipped.
    let img = scene.join("images/00000003.jpg");
    let mut bytes = std::fs::read(&img).unwrap();
    bytes.push(0);
    std::fs::write(&img, &bytes).unwrap();
    let fused = tmp.path().join("f.ply");
    let err = fails(&mut fuse(&scene, &work, &fused));
    assert!(err.contains("00000003.jpg") && err.contains("changed"), "{err}");
    let e = ok(estimate(&scene, &work).arg("-v"));
    let recomputed = count(&e, "recomputed");
    assert!(recomputed >= 1 && count(&e, "skipped") >= 1, "{e}");
    assert_eq!(recomputed + count(&e, "skipped"), 7, "{e}");
    assert!(e.contains("image 00000003.jpg changed"), "{e}");
    ok(&mut fuse(&scene, &work, &fused));

    // Another option: named, with the way out; --restart recomputes every view.
    let err = fails(estimate(&scene, &work).args(["--numdepth", "96"]));
    assert!(
        err.contains("numdepth") && err.contains("192") && err.contains("96") && err.contains("--restart"),
        "{err}"
    );
    // Other models: a manifest that differs by one byte.
    let models = tmp.path().join("models");
    std::fs::create_dir_all(&models).unwrap();
    let repo_models = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models");
    for e in std::fs::read_dir(&repo_models).unwrap() {
        let e = e.unwrap();
        if e.file_name() != "manifest.json" {
            std::os::unix::fs::symlink(e.path(), models.join(e.file_name())).unwrap();
        }
    }
    let mut manifest = std::fs::read(repo_models.join("manifest.json")).unwrap();
    manifest.push(b'\n');
    std::fs::write(models.join("manifest.json"), manifest).unwrap();
    let err = fails(estimate(&scene, &work).arg("--models").arg(&models));
    assert!(err.contains("models_manifest_sha256") && err.contains("--models"), "{err}");
    let e = ok(estimate(&scene, &work).args(["--numdepth", "96", "--restart"]));
    assert_eq!(count(&e, "recomputed"), 7, "{e}");

    // A corrupt depth file: fuse names it, estimate recomputes that one view.
    let work = tmp.path().join("w2");
    copy_dir(ref_work, &work);
    let pfm = work.join("depth/00000002.pfm");
    let bytes = std::fs::read(&pfm).unwrap();
    std::fs::write(&pfm, &bytes[..bytes.len() / 2]).unwrap();
    let err = fails(&mut fuse(&example(), &work, &fused));
    assert!(err.contains("00000002.pfm") && err.contains("estimate"), "{err}");
    let e = ok(&mut estimate(&example(), &work));
    assert_eq!((count(&e, "recomputed"), count(&e, "skipped")), (1, 6), "{e}");
    assert_same_store(ref_work, &work);
    // A missing depth file and a missing record.
    std::fs::remove_file(work.join("depth/00000004_conf2.pfm")).unwrap();
    let err = fails(&mut fuse(&example(), &work, &fused));
    assert!(err.contains("00000004_conf2.pfm"), "{err}");
    std::fs::remove_file(work.join("records/00000005.json")).unwrap();
    let err = fails(&mut fuse(&example(), &work, &fused));
    assert!(err.contains("view 5") && err.contains("cdsmvs-run estimate"), "{err}");
    let e = ok(&mut estimate(&example(), &work));
    assert_eq!((count(&e, "estimated"), count(&e, "recomputed")), (1, 1), "{e}");
    assert_same_store(ref_work, &work);
    // Not a store at all.
    let err = fails(&mut fuse(&example(), tmp.path(), &fused));
    assert!(err.contains("not a depth store"), "{err}");
    assert!(!fused.with_file_name("never.ply").exists());
}

/// `fuse --sparse-out`: with `--all-views`, byte for byte the one-shot run's sparse model; streamed
/// (K neighbours), a model with one point per PLY vertex whose tracks name the stored views.
#[test]
fn fuse_writes_the_sparse_model_of_the_one_shot_run() {
    let (work, _) = reference();
    let tmp = tempfile::tempdir().unwrap();
    let one = tmp.path().join("one");
    ok(bin()
        .arg(example())
        .args(SIZE)
        .args(FUSE)
        .arg("-q")
        .arg("--out")
        .arg(tmp.path().join("one.ply"))
        .arg("--sparse-out")
        .arg(&one));
    let two = tmp.path().join("two");
    ok(fuse(&example(), work, &tmp.path().join("two.ply")).arg("--all-views").arg("--sparse-out").arg(&two));
    for f in ["cameras.bin", "images.bin", "points3D.bin", "points3D.ply"] {
        let (a, b) = (std::fs::read(one.join(f)).unwrap(), std::fs::read(two.join(f)).unwrap());
        assert!(a == b, "{f} differs between the one-shot run and fuse --all-views");
    }
    let k = tmp.path().join("k");
    let ply = tmp.path().join("k.ply");
    ok(fuse(&example(), work, &ply)
        .args(["--neighbours", "3", "--max-memory", "1M", "--sparse-out"])
        .arg(&k));
    let n = cdsmvs::io::ply::read_ply(&ply).unwrap().points.len();
    let sparse = cdsmvs::io::ply::read_ply(k.join("points3D.ply")).unwrap().points.len();
    assert!(n > 1000 && sparse == n, "{sparse} sparse points for {n} fused");
    // points3D.bin: u64 count, then per point id, xyz, rgb, error, track length and (image, point2D).
    let bin = std::fs::read(k.join("points3D.bin")).unwrap();
    let count = u64::from_le_bytes(bin[..8].try_into().unwrap()) as usize;
    assert_eq!(count, n);
    let (mut at, mut images) = (8, std::collections::BTreeSet::new());
    for _ in 0..count {
        at += 8 + 24 + 3 + 8;
        let len = u64::from_le_bytes(bin[at..at + 8].try_into().unwrap()) as usize;
        assert!(len >= 2, "a track of {len} views");
        at += 8;
        for e in 0..len {
            images.insert(u32::from_le_bytes(bin[at + 8 * e..at + 8 * e + 4].try_into().unwrap()));
        }
        at += 8 * len;
    }
    assert_eq!(at, bin.len());
    assert!(images.iter().all(|&i| (1..=7).contains(&i)) && images.len() > 3, "{images:?}");
    // Its options are checked before any work.
    let e = fails(fuse(&example(), work, &ply).args(["--sparse-max-points", "10"]));
    assert!(e.contains("--sparse-out"), "{e}");
    let e = fails(fuse(&example(), work, &ply).arg("--sparse-out").arg(work));
    assert!(e.contains("--sparse-out"), "{e}");
}
