//! Our outputs read by COLMAP itself (apt `colmap` 3.8, started here), on the bundled example
//! scene with the bundled models:
//!
//! * `colmap poisson_mesher` meshes the `--colmap-workspace` `fused.ply` (a non-empty mesh);
//! * `colmap stereo_fusion` on the same workspace writes a `fused.ply.vis` that our reader reads
//!   with the layout of ours (one entry per point of its `fused.ply`, image indices in range), and
//!   ours has one entry per point of our `fused.ply`, the images that confirmed it;
//! * `colmap model_analyzer` and `colmap model_converter` read `--sparse-out` with our counts;
//! * the sparse-out options' named errors.
//!
//! Skips with a reason when `colmap` is not on PATH, except under `CI=true`, where that fails.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

#[path = "common/colmap_tool.rs"]
mod colmap_tool;

use cdsmvs::io::colmap_workspace::read_visibility;
use cdsmvs::io::ply::read_ply;
use colmap_tool::{colmap_output, require_colmap as colmap};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"))
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn check(o: &Output) {
    assert!(o.status.success(), "cdsmvs-run failed:\n{}", String::from_utf8_lossy(&o.stderr));
}

/// One run of the example scene writing every output (shared by the tests).
struct Run {
    dir: PathBuf,
}

fn example_run() -> &'static Run {
    static RUN: OnceLock<Run> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("colmap_outputs");
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let o = bin()
            .arg(repo().join("examples/synthetic"))
            .args(["--max-size", "320", "--disp-thresh", "0.5", "--quiet"])
            .arg("--out")
            .arg(dir.join("fused.ply"))
            .arg("--colmap-workspace")
            .arg(dir.join("ws"))
            .arg("--sparse-out")
            .arg(dir.join("sparse"))
            .output()
            .unwrap();
        check(&o);
        Run { dir }
    })
}

fn ply_faces(path: &Path) -> usize {
    let bytes = std::fs::read(path).unwrap();
    let end = bytes.windows(10).position(|w| w == b"end_header").expect("a PLY header");
    let header = String::from_utf8_lossy(&bytes[..end]);
    header
        .lines()
        .find_map(|l| l.strip_prefix("element face ").map(|n| n.trim().parse().unwrap()))
        .unwrap_or(0)
}

#[test]
fn poisson_mesher_meshes_the_workspace_cloud() {
    let Some(()) = colmap() else { return };
    let run = example_run();
    let ws = run.dir.join("ws");
    // The workspace's fused.ply is the --out cloud, byte for byte.
    assert_eq!(
        std::fs::read(ws.join("fused.ply")).unwrap(),
        std::fs::read(run.dir.join("fused.ply")).unwrap()
    );
    let mesh = run.dir.join("meshed-poisson.ply");
    // The example's 25k points are sparse for Poisson's default trim (10: every vertex of this
    // cloud has a density value below it); depth 9 and trim 5 keep the run short and the mesh.
    colmap_output(
        &[
            "poisson_mesher",
            "--input_path",
            ws.join("fused.ply").to_str().unwrap(),
            "--output_path",
            mesh.to_str().unwrap(),
            "--PoissonMeshing.depth",
            "9",
            "--PoissonMeshing.trim",
            "5",
        ],
        None,
    );
    let faces = ply_faces(&mesh);
    eprintln!("poisson mesh of the example scene: {faces} faces");
    assert!(faces > 100, "{faces} faces");
}

#[test]
fn visibility_files_match_colmaps_own() {
    let Some(()) = colmap() else { return };
    let run = example_run();
    let ws = run.dir.join("ws");
    let ours = read_visibility(ws.join("fused.ply.vis")).unwrap();
    let cloud = read_ply(ws.join("fused.ply")).unwrap();
    assert_eq!(ours.len(), cloud.points.len());
    let images = std::fs::read_to_string(ws.join("stereo/fusion.cfg")).unwrap().lines().count();
    assert_eq!(images, 7);
    assert!(ours.iter().all(|v| v.len() >= 2 && v.iter().all(|&i| (i as usize) < images)));
    // The workspace keeps the images' own names.
    let names: Vec<String> =
        std::fs::read_to_string(ws.join("stereo/fusion.cfg")).unwrap().lines().map(str::to_string).collect();
    assert_eq!(names[0], "00000000.jpg");
    assert!(ws.join("images/00000000.jpg").is_file());

    // COLMAP's fusion of the same workspace writes its .vis in the layout our reader reads.
    let theirs_ply = run.dir.join("colmap-fused.ply");
    colmap_output(
        &[
            "stereo_fusion",
            "--workspace_path",
            ws.to_str().unwrap(),
            "--workspace_format",
            "COLMAP",
            "--input_type",
            "geometric",
            "--output_path",
            theirs_ply.to_str().unwrap(),
        ],
        None,
    );
    let theirs = read_visibility(run.dir.join("colmap-fused.ply.vis")).unwrap();
    let theirs_cloud = read_ply(&theirs_ply).unwrap();
    assert!(!theirs.is_empty());
    assert_eq!(theirs.len(), theirs_cloud.points.len());
    assert!(theirs.iter().all(|v| !v.is_empty() && v.iter().all(|&i| (i as usize) < images)));
}

/// `key: number` from COLMAP's model_analyzer log.
fn analyzer_count(text: &str, key: &str) -> Option<usize> {
    text.lines().find_map(|l| {
        let rest = &l[l.find(key)? + key.len()..];
        rest.trim_start_matches([':', ' ']).split_whitespace().next()?.parse().ok()
    })
}

#[test]
fn colmap_reads_the_sparse_model() {
    let Some(()) = colmap() else { return };
    let run = example_run();
    let sparse = run.dir.join("sparse");
    let text = colmap_output(&["model_analyzer", "--path", sparse.to_str().unwrap()], None);
    let ply = read_ply(sparse.join("points3D.ply")).unwrap();
    assert_eq!(analyzer_count(&text, "Images"), Some(7), "{text}");
    assert_eq!(analyzer_count(&text, "Points"), Some(ply.points.len()), "{text}");
    assert_eq!(ply.points.len(), read_ply(run.dir.join("fused.ply")).unwrap().points.len());
    // And converts it to text, naming the images by their own names.
    let txt = run.dir.join("sparse-txt");
    std::fs::create_dir_all(&txt).unwrap();
    colmap_output(
        &[
            "model_converter",
            "--input_path",
            sparse.to_str().unwrap(),
            "--output_path",
            txt.to_str().unwrap(),
            "--output_type",
            "TXT",
        ],
        None,
    );
    let images = std::fs::read_to_string(txt.join("images.txt")).unwrap();
    assert!(images.contains(" 00000003.jpg"), "{}", &images[..images.len().min(2000)]);
}

#[test]
fn sparse_out_options_have_named_errors() {
    let dir = tempfile::tempdir().unwrap();
    let ex = repo().join("examples/synthetic");
    let fail = |args: &[&str], want: &str| {
        let o = bin().arg(&ex).arg("--out").arg(dir.path().join("f.ply")).args(args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?} succeeded");
        assert!(!err.contains("panicked"), "{err}");
        assert!(err.contains(want), "{args:?}: {err}");
    };
    let sp = dir.path().join("sp");
    let file = dir.path().join("a-file");
    std::fs::write(&file, b"x").unwrap();
    fail(&["--sparse-out", sp.to_str().unwrap(), "--sparse-max-points", "0"], "--sparse-max-points");
    fail(&["--sparse-out", sp.to_str().unwrap(), "--sparse-max-points", "many"], "--sparse-max-points");
    fail(&["--sparse-max-points", "10"], "--sparse-out");
    fail(&["--sparse-out", file.to_str().unwrap()], "--sparse-out");
    assert!(!sp.exists(), "nothing written before the options were checked");
}
