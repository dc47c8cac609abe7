//! Raw (distorted) COLMAP models against COLMAP's own undistorted workspace: COLMAP (CPU)
//! reconstructs 12 images of DTU scan 24 at 800x600 with a `SIMPLE_RADIAL` and with an `OPENCV`
//! camera; `cdsmvs-run` then runs on the raw model (undistorting on load) and on the workspace
//! `colmap image_undistorter` made of it, with the same settings.
//!
//! * the views' cameras and sizes are COLMAP's undistorted ones (to 1e-9);
//! * depth maps: over pixels with depth in both runs, the relative difference has p99 below 1 %
//!   (measured: p50 1.2e-4, p99 3.0e-3 with OPENCV)
//!   (the inputs differ only by COLMAP's and our rounding: within one grey level);
//! * the fused clouds' point counts agree within 5 % (measured: 0.4-1.2 %; Gipuma's thresholds flip
//!   pixels near them), and the `--colmap-workspace` written from the
//!   raw model has COLMAP's undistorted cameras;
//! * `estimate` + `fuse --all-views` read the raw model the same way (the one-shot run's cloud, 1 %).
//!
//! The numbers are printed (`--nocapture`). Needs `colmap` on PATH and `../shared/data/dtu_scan24`;
//! each test skips with a reason when one is missing, except under `CI=true`, where that fails.

#[path = "common/colmap_tool.rs"]
mod colmap_tool;
mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use cdsmvs::io::depth_maps::read_pfm;
use cdsmvs::scene::colmap::ColmapModel;
use cdsmvs::scene::{Scene, SceneOptions};
use colmap_tool::run_colmap;

/// View 0 of DTU and its neighbours on the first two arcs.
const DTU_VIEWS: [u32; 12] = [0, 1, 2, 3, 7, 8, 9, 10, 11, 12, 13, 14];

/// COLMAP project (`raw/`: images, database, sparse/0) and its undistorted workspace.
struct Fixture {
    raw: PathBuf,
    undistorted: PathBuf,
}

fn build(model: &str) -> Option<Fixture> {
    let dtu = common::shared_file("data/dtu_scan24")?;
    colmap_tool::require_colmap()?;
    let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("colmap_raw_{model}"));
    let _ = std::fs::remove_dir_all(&root);
    let raw = root.join("raw");
    let images = raw.join("images");
    std::fs::create_dir_all(&images).unwrap();
    for id in DTU_VIEWS {
        let img = image::open(dtu.join(format!("images/{id:08}.jpg"))).unwrap().to_rgb8();
        let small = image::imageops::resize(&img, 800, 600, image::imageops::FilterType::Triangle);
        // PNG: image_undistorter writes the format it reads, and JPEG would add its own noise.
        small.save(images.join(format!("{id:08}.png"))).unwrap();
    }
    let db = raw.join("database.db");
    let (db_s, img_s) = (db.to_str().unwrap(), images.to_str().unwrap());
    std::fs::create_dir_all(raw.join("sparse")).unwrap();
    let t = Instant::now();
    #[rustfmt::skip]
    run_colmap(
        &["feature_extractor", "--database_path", db_s, "--image_path", img_s,
          "--ImageReader.camera_model", model, "--ImageReader.single_camera", "1",
          "--SiftExtraction.use_gpu", "0", "--SiftExtraction.max_num_features", "4096"],
        &root.join("feature_extractor.log"),
    );
    run_colmap(
        &["exhaustive_matcher", "--database_path", db_s, "--SiftMatching.use_gpu", "0"],
        &root.join("exhaustive_matcher.log"),
    );
    // The mapper's RANSAC is not deterministic and 12 views are few for an 8-parameter camera: it
    // sometimes finds no initial pair; such a run is tried again (three times at most).
    let mut tries = 0;
    loop {
        tries += 1;
        let _ = std::fs::remove_dir_all(raw.join("sparse"));
        std::fs::create_dir_all(raw.join("sparse")).unwrap();
        let o = Command::new("colmap")
            .args(["mapper", "--database_path", db_s, "--image_path", img_s, "--output_path"])
            .arg(raw.join("sparse"))
            // DTU's neighbouring views are about 10 degrees apart: below the default initial pair's
            // 16 degrees and 100 inliers, the mapper often finds no pair at all.
            .args(["--Mapper.init_min_tri_angle", "4", "--Mapper.init_min_num_inliers", "50"])
            .env("QT_QPA_PLATFORM", "offscreen")
            .output()
            .expect("colmap could not be started");
        std::fs::write(root.join(format!("mapper_{tries}.log")), [o.stdout, o.stderr].concat()).unwrap();
        if o.status.success() && raw.join("sparse/0").is_dir() {
            break;
        }
        assert!(tries < 3, "colmap mapper failed {tries} times; see {}", root.display());
    }
    let undistorted = root.join("undistorted");
    #[rustfmt::skip]
    run_colmap(
        &["image_undistorter", "--image_path", img_s, "--input_path", raw.join("sparse/0").to_str().unwrap(),
          "--output_path", undistorted.to_str().unwrap()],
        &root.join("image_undistorter.log"),
    );
    let m = ColmapModel::read(&raw.join("sparse/0")).unwrap();
    let cams: Vec<String> =
        m.cameras.values().map(|c| format!("{} {:?}", c.model.name(), c.params)).collect();
    eprintln!("{model}: COLMAP took {:.1} s; cameras {cams:?}", t.elapsed().as_secs_f64());
    Some(Fixture { raw, undistorted })
}

fn engine(args: &[&str], scene: &Path) -> String {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    let o = Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"))
        .args(args)
        .arg(scene)
        .args(["--models", models.to_str().unwrap(), "--max-size", "512", "--views", "3"])
        .output()
        .expect("cdsmvs-run could not be started");
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "cdsmvs-run {args:?} {} failed:\n{err}", scene.display());
    err
}

fn ply_vertices(path: &Path) -> usize {
    let bytes = std::fs::read(path).unwrap();
    let head = String::from_utf8_lossy(&bytes[..bytes.len().min(2000)]).into_owned();
    let line = head.lines().find(|l| l.starts_with("element vertex")).expect("a PLY header");
    line.split_whitespace().nth(2).unwrap().parse().unwrap()
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn raw_against_undistorted(model: &str) {
    let Some(f) = build(model) else { return };
    let raw = Scene::open(&f.raw, &SceneOptions::default()).unwrap();
    let und = Scene::open(&f.undistorted, &SceneOptions::default()).unwrap();
    assert_eq!(raw.views.len(), DTU_VIEWS.len(), "the mapper registered only some of the images");
    assert_eq!(raw.views.len(), und.views.len());
    for (a, b) in raw.views.iter().zip(&und.views) {
        assert_eq!((&a.name, a.width, a.height), (&b.name, b.width, b.height));
        assert!(a.undistortion.is_some() && b.undistortion.is_none(), "view {}", a.name);
        assert!(
            (a.camera.k - b.camera.k).abs().max() < 1e-9,
            "view {}: {} vs {}",
            a.name,
            a.camera.k,
            b.camera.k
        );
        assert!((a.camera.extrinsic - b.camera.extrinsic).abs().max() < 1e-9);
    }
    assert_eq!(raw.pairs, und.pairs);

    let out = f.raw.parent().unwrap().join("runs");
    let _ = std::fs::remove_dir_all(&out);
    let mut clouds = Vec::new();
    let mut seconds = Vec::new();
    for (name, scene) in [("raw", &f.raw), ("undistorted", &f.undistorted)] {
        let d = out.join(name);
        std::fs::create_dir_all(&d).unwrap();
        let t = Instant::now();
        #[rustfmt::skip]
        engine(
            &["--out", d.join("fused.ply").to_str().unwrap(), "--depth-dir", d.join("depth").to_str().unwrap(),
              "--colmap-workspace", d.join("ws").to_str().unwrap(), "--quiet"],
            scene,
        );
        seconds.push(t.elapsed().as_secs_f64());
        clouds.push(ply_vertices(&d.join("fused.ply")));
    }
    let mut rel = Vec::new();
    let (mut only_raw, mut only_und, mut both) = (0usize, 0usize, 0usize);
    for v in &raw.views {
        let a = read_pfm(&out.join(format!("raw/depth/{}.pfm", v.name))).unwrap();
        let b = read_pfm(&out.join(format!("undistorted/depth/{}.pfm", v.name))).unwrap();
        assert_eq!(a.dim(), b.dim());
        for (x, y) in a.iter().zip(b.iter()) {
            match (*x > 0.0, *y > 0.0) {
                (true, true) => {
                    both += 1;
                    rel.push((f64::from(*x) / f64::from(*y) - 1.0).abs());
                }
                (true, false) => only_raw += 1,
                (false, true) => only_und += 1,
                _ => {}
            }
        }
    }
    let over1 = rel.iter().filter(|&&r| r > 0.01).count() as f64 / rel.len() as f64;
    let p50 = percentile(&mut rel, 0.5);
    let p99 = percentile(&mut rel, 0.99);
    let (nr, nu) = (clouds[0] as f64, clouds[1] as f64);
    eprintln!(
        "{model}: depth |raw / undistorted - 1| over {both} pixels: p50 {p50:.2e}, p99 {p99:.2e}, {:.2} % above 1 %; depth only in raw \
         {only_raw}, only in undistorted {only_und}; fused points raw {} vs undistorted {} ({:+.2} %); {:.0} s and {:.0} s",
        over1 * 100.0,
        clouds[0],
        clouds[1],
        (nr / nu - 1.0) * 100.0,
        seconds[0],
        seconds[1]
    );
    assert!(p99 < 0.01, "{model}: p99 relative depth difference {p99}");
    assert!((nr / nu - 1.0).abs() < 0.05, "{model}: {nr} vs {nu} points");
    // The workspace written from the raw model has COLMAP's undistorted cameras.
    let ws = ColmapModel::read(&out.join("raw/ws/sparse")).unwrap();
    let colmap = ColmapModel::read(&f.undistorted.join("sparse")).unwrap();
    assert_eq!(colmap.cameras.len(), 1);
    let c = colmap.cameras.values().next().unwrap();
    assert_eq!(ws.cameras.len(), raw.views.len());
    // Ours is at the network size: COLMAP's camera scaled to it.
    for cam in ws.cameras.values() {
        let (sx, sy) = (cam.width as f64 / c.width as f64, cam.height as f64 / c.height as f64);
        let want = [c.params[0] * sx, c.params[1] * sy, c.params[2] * sx, c.params[3] * sy];
        for (a, b) in cam.params.iter().zip(want) {
            assert!(
                (a / b - 1.0).abs() < 1e-6,
                "workspace camera {:?} vs COLMAP's {:?} scaled",
                cam.params,
                c.params
            );
        }
    }

    // The store path reads the raw model the same way: estimate + fuse --all-views give the
    // one-shot run's cloud.
    let work = out.join("store");
    engine(&["estimate", "--work", work.to_str().unwrap(), "--quiet"], &f.raw);
    let fused = out.join("store.ply");
    let o = Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"))
        .args([
            "fuse",
            "--work",
            work.to_str().unwrap(),
            "--out",
            fused.to_str().unwrap(),
            "--all-views",
            "--quiet",
        ])
        .arg(&f.raw)
        .output()
        .unwrap();
    assert!(o.status.success(), "fuse: {}", String::from_utf8_lossy(&o.stderr));
    let stored = ply_vertices(&fused);
    eprintln!(
        "{model}: estimate + fuse --all-views on the raw model: {stored} points (one-shot {})",
        clouds[0]
    );
    assert!((stored as f64 / nr - 1.0).abs() < 0.01, "{stored} vs {nr}");
}

#[test]
fn simple_radial_model_read_raw_equals_colmap_undistorted_workspace() {
    raw_against_undistorted("SIMPLE_RADIAL");
}

#[test]
fn opencv_model_read_raw_equals_colmap_undistorted_workspace() {
    raw_against_undistorted("OPENCV");
}
