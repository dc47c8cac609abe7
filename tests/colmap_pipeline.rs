//! End to end from photographs: COLMAP (CPU) reconstructs 12 images of DTU scan 24 scaled to
//! 800x600, then the scene is read natively and `cdsmvs-run` runs on it.
//!
//! * view selection of DTU view 0 from the sparse points (MVSNet score) agrees with DTU's pair.txt;
//! * COLMAP's text and binary export of the model open as identical scenes;
//! * the engine's depth of view 0 on the COLMAP scene equals, up to the global scale between the
//!   COLMAP and DTU frames, its depth on the MVSNet layout of the same images and sources: the
//!   per-pixel ratio over pixels valid in both has `(p90 - p10) / median` below 2 %. Valid: finite,
//!   inside both depth ranges, stage-3 confidence above 0.5 in both, and textured (grey-level standard
//!   deviation over the 9x9 window above 0.01; the uniform white background constrains nothing and
//!   the two runs' guesses there differ by several percent).
//!
//! Needs `colmap` on PATH, `../shared/data/dtu_scan24` and, for the engine, `build/official`
//! (`make official-models`); each test skips with a reason when one is missing, except under
//! `CI=true`, where that fails.

#[path = "common/colmap_tool.rs"]
mod colmap_tool;
mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::Instant;

use cdsmvs::io::depth_maps::read_pfm;
use cdsmvs::io::images::{load_rgb, resize_bilinear};
use cdsmvs::scene::cam_file::read_cam_file;
use cdsmvs::scene::{Scene, SceneOptions};
use colmap_tool::run_colmap;
use common::shared_file;
use ndarray::Array2;

/// The DTU views reconstructed: view 0 and its neighbourhood on the first two arcs.
const DTU_VIEWS: [u32; 12] = [0, 1, 2, 3, 7, 8, 9, 10, 11, 12, 13, 14];

fn ci() -> bool {
    std::env::var("CI").as_deref() == Ok("true")
}

/// `None` (with a one-line reason) when the test cannot run here; a failure under `CI=true`.
fn skip(reason: &str) -> Option<()> {
    if ci() {
        panic!("{reason} (CI=true requires it)");
    }
    eprintln!("skipping: {reason}");
    None
}

fn colmap_available() -> bool {
    Command::new("colmap").arg("help").output().is_ok_and(|o| o.status.success())
}

fn official_models() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("build/official");
    if dir.join("manifest.json").is_file() {
        return Some(dir);
    }
    skip(&format!("{} not found (run `make official-models`)", dir.display()))?;
    None
}

struct Fixture {
    dtu: PathBuf,
    /// COLMAP project: images/ (800x600), database.db, sparse/0/.
    project: PathBuf,
    colmap_seconds: f64,
}

fn build_fixture() -> Option<Fixture> {
    let dtu = shared_file("data/dtu_scan24")?;
    if !colmap_available() {
        skip("`colmap` is not on PATH (apt-get install colmap)")?;
    }
    let project = Path::new(env!("CARGO_TARGET_TMPDIR")).join("colmap_pipeline");
    let _ = std::fs::remove_dir_all(&project);
    let images = project.join("images");
    std::fs::create_dir_all(&images).unwrap();
    for id in DTU_VIEWS {
        let src = dtu.join(format!("images/{id:08}.jpg"));
        let img = image::open(&src).unwrap().to_rgb8();
        let small = image::imageops::resize(&img, 800, 600, image::imageops::FilterType::Triangle);
        let f = std::fs::File::create(images.join(format!("{id:08}.jpg"))).unwrap();
        let mut enc = image::codecs::jpeg::JpegEncoder::new_with_quality(std::io::BufWriter::new(f), 95);
        enc.encode_image(&small).unwrap();
    }
    let db = project.join("database.db");
    let (db_s, img_s) = (db.to_str().unwrap(), images.to_str().unwrap());
    let sparse = project.join("sparse");
    std::fs::create_dir_all(&sparse).unwrap();
    let t = Instant::now();
    run_colmap(
        &[
            "feature_extractor",
            "--database_path",
            db_s,
            "--image_path",
            img_s,
            "--ImageReader.camera_model",
            "PINHOLE",
            "--ImageReader.single_camera",
            "1",
            "--SiftExtraction.use_gpu",
            "0",
            "--SiftExtraction.max_num_features",
            "4096",
        ],
        &project.join("feature_extractor.log"),
    );
    run_colmap(
        &["exhaustive_matcher", "--database_path", db_s, "--SiftMatching.use_gpu", "0"],
        &project.join("exhaustive_matcher.log"),
    );
    run_colmap(
        &[
            "mapper",
            "--database_path",
            db_s,
            "--image_path",
            img_s,
            "--output_path",
            sparse.to_str().unwrap(),
        ],
        &project.join("mapper.log"),
    );
    let colmap_seconds = t.elapsed().as_secs_f64();
    eprintln!("COLMAP (features, exhaustive matching, mapper) took {colmap_seconds:.1} s");
    Some(Fixture { dtu, project, colmap_seconds })
}

fn fixture() -> Option<&'static Fixture> {
    static F: OnceLock<Option<Fixture>> = OnceLock::new();
    F.get_or_init(build_fixture).as_ref()
}

fn view_of<'a>(scene: &'a Scene, name: &str) -> &'a cdsmvs::View {
    scene.views.iter().find(|v| v.name == name).unwrap_or_else(|| panic!("view {name} is not in the scene"))
}

#[test]
fn view_selection_from_sparse_points_agrees_with_dtu_pairs() {
    let Some(f) = fixture() else { return };
    let scene = Scene::open(&f.project, &SceneOptions::default()).unwrap();
    assert_eq!(scene.views.len(), DTU_VIEWS.len(), "the mapper registered only some of the images");
    let v0 = view_of(&scene, "00000000");
    let top: Vec<u32> =
        scene.pairs[v0.index].iter().take(4).map(|&(j, _)| scene.views[j].name.parse().unwrap()).collect();
    eprintln!(
        "view 0: sources {:?}",
        scene.pairs[v0.index].iter().map(|&(j, s)| (scene.views[j].name.clone(), s)).collect::<Vec<_>>()
    );
    for s in &top {
        assert!(
            [1, 9, 10, 11, 12, 2].contains(s),
            "view 0's top 4 sources {top:?} are not all among DTU's 1 9 10 11 12 2"
        );
    }
    assert_eq!(top.len(), 4);
    // Every view of this compact set has sources, and depth ranges bracket the sparse depths.
    for (v, p) in scene.views.iter().zip(&scene.pairs) {
        assert!(!p.is_empty(), "view {} has no sources", v.name);
        let r = v.depth.unwrap();
        assert!(r.min > 0.0 && r.max.unwrap() > r.min && r.num == Some(192));
    }
}

#[test]
fn text_and_binary_exports_open_as_identical_scenes() {
    let Some(f) = fixture() else { return };
    let model = f.project.join("sparse/0");
    let mut scenes = Vec::new();
    for kind in ["TXT", "BIN"] {
        let out = f.project.join(format!("export_{kind}"));
        std::fs::create_dir_all(&out).unwrap();
        run_colmap(
            &[
                "model_converter",
                "--input_path",
                model.to_str().unwrap(),
                "--output_path",
                out.to_str().unwrap(),
                "--output_type",
                kind,
            ],
            &f.project.join(format!("model_converter_{kind}.log")),
        );
        let opts = SceneOptions { image_dir: Some(f.project.join("images")), ..Default::default() };
        scenes.push(Scene::open(&out, &opts).unwrap());
    }
    let (t, b) = (&scenes[0], &scenes[1]);
    assert_eq!(t.views.len(), b.views.len());
    for (x, y) in t.views.iter().zip(&b.views) {
        assert_eq!((&x.name, &x.image_path, x.width, x.height), (&y.name, &y.image_path, y.width, y.height));
        assert_eq!(x.camera, y.camera, "view {}", x.name);
        assert_eq!(x.depth, y.depth, "view {}", x.name);
    }
    assert_eq!(t.pairs, b.pairs);
    // The mapper's own model reads the same as well.
    let m = Scene::open(&model, &SceneOptions::default()).unwrap();
    assert_eq!(m.pairs, b.pairs);
    assert!(m.views.iter().zip(&b.views).all(|(x, y)| x.camera == y.camera && x.depth == y.depth));
}

#[test]
fn undistorted_dense_workspace_opens_with_the_same_cameras() {
    let Some(f) = fixture() else { return };
    let dense = f.project.join("dense");
    let _ = std::fs::remove_dir_all(&dense);
    run_colmap(
        &[
            "image_undistorter",
            "--image_path",
            f.project.join("images").to_str().unwrap(),
            "--input_path",
            f.project.join("sparse/0").to_str().unwrap(),
            "--output_path",
            dense.to_str().unwrap(),
        ],
        &f.project.join("image_undistorter.log"),
    );
    let ws = Scene::open(&dense, &SceneOptions::default()).unwrap();
    let sparse = Scene::open(f.project.join("sparse/0"), &SceneOptions::default()).unwrap();
    assert_eq!(ws.views.len(), sparse.views.len());
    for (x, y) in ws.views.iter().zip(&sparse.views) {
        assert!(x.image_path.starts_with(dense.join("images")), "{}", x.image_path.display());
        assert_eq!(x.name, y.name);
        assert!((x.camera.extrinsic - y.camera.extrinsic).abs().max() < 1e-9, "view {}", x.name);
        // A PINHOLE model undistorts to itself, up to the size COLMAP picks.
        let (sx, sy) = (f64::from(x.width) / f64::from(y.width), f64::from(x.height) / f64::from(y.height));
        let k = y.camera.scaled(sx, sy).k;
        assert!((x.camera.k - k).abs().max() < 2.0, "view {}: {} vs {}", x.name, x.camera.k, k);
    }
    assert_eq!(ws.pairs, sparse.pairs);
}

fn run_engine(scene: &Path, models: &Path, refs: &str, out: &Path, depth_dir: &Path) -> (f64, String) {
    let t = Instant::now();
    let o = Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"))
        .arg(scene)
        .args([
            "--models",
            models.to_str().unwrap(),
            "--max-size",
            "640",
            "--views",
            "3",
            "--refs",
            refs,
            "--quiet",
        ])
        .arg("--out")
        .arg(out)
        .arg("--depth-dir")
        .arg(depth_dir)
        .output()
        .expect("cdsmvs-run could not be started");
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "cdsmvs-run {} failed:\n{err}", scene.display());
    (t.elapsed().as_secs_f64(), err)
}

/// The reference image as the engine feeds it (bilinear to `h x w`), grey in [0, 1].
fn grey(path: &Path, h: usize, w: usize) -> Array2<f64> {
    let img = resize_bilinear(&load_rgb(path).unwrap(), h, w).unwrap();
    Array2::from_shape_fn((h, w), |(y, x)| (0..3).map(|c| f64::from(img[[c, y, x]])).sum::<f64>() / 3.0)
}

/// Standard deviation of `g` over the `(2r+1)^2` window around each pixel (clamped at the border).
fn local_std(g: &Array2<f64>, r: usize) -> Array2<f64> {
    let (h, w) = g.dim();
    // Integral images of g and g^2 with a zero first row and column.
    let mut s1 = Array2::<f64>::zeros((h + 1, w + 1));
    let mut s2 = Array2::<f64>::zeros((h + 1, w + 1));
    for y in 0..h {
        for x in 0..w {
            let v = g[[y, x]];
            s1[[y + 1, x + 1]] = v + s1[[y, x + 1]] + s1[[y + 1, x]] - s1[[y, x]];
            s2[[y + 1, x + 1]] = v * v + s2[[y, x + 1]] + s2[[y + 1, x]] - s2[[y, x]];
        }
    }
    Array2::from_shape_fn((h, w), |(y, x)| {
        let (y0, y1, x0, x1) =
            (y.saturating_sub(r), (y + r + 1).min(h), x.saturating_sub(r), (x + r + 1).min(w));
        let n = ((y1 - y0) * (x1 - x0)) as f64;
        let sum = |s: &Array2<f64>| s[[y1, x1]] - s[[y0, x1]] - s[[y1, x0]] + s[[y0, x0]];
        let m = sum(&s1) / n;
        (sum(&s2) / n - m * m).max(0.0).sqrt()
    })
}

fn percentile(v: &[f64], p: f64) -> f64 {
    v[((v.len() - 1) as f64 * p).round() as usize]
}

#[test]
fn engine_depth_on_colmap_scene_matches_mvsnet_layout_up_to_scale() {
    let Some(f) = fixture() else { return };
    let Some(models) = official_models() else {
        return;
    };
    let colmap_scene = Scene::open(&f.project, &SceneOptions::default()).unwrap();

    // The MVSNet layout of the same 800x600 images: DTU's cameras scaled by 1/2, DTU's depth line,
    // and the sources COLMAP's view selection chose (so only the frame differs).
    let mvs = f.project.join("mvsnet");
    std::fs::create_dir_all(mvs.join("cams")).unwrap();
    std::fs::create_dir_all(mvs.join("images")).unwrap();
    for id in DTU_VIEWS {
        let name = format!("{id:08}");
        std::fs::copy(f.project.join(format!("images/{name}.jpg")), mvs.join(format!("images/{name}.jpg")))
            .unwrap();
        let (cam, depth) = read_cam_file(&f.dtu.join(format!("cams/{name}_cam.txt"))).unwrap();
        let k = cam.scaled(0.5, 0.5).k;
        let e = cam.extrinsic;
        let mut s = String::from("extrinsic\n");
        for r in 0..4 {
            s.push_str(&format!("{} {} {} {}\n", e[(r, 0)], e[(r, 1)], e[(r, 2)], e[(r, 3)]));
        }
        s.push_str("\nintrinsic\n");
        for r in 0..3 {
            s.push_str(&format!("{} {} {}\n", k[(r, 0)], k[(r, 1)], k[(r, 2)]));
        }
        let d = depth.unwrap();
        s.push_str(&format!("\n{} {}\n", d.min, d.interval));
        std::fs::write(mvs.join(format!("cams/{name}_cam.txt")), s).unwrap();
    }
    let mut pair = format!("{}\n", colmap_scene.views.len());
    for (v, p) in colmap_scene.views.iter().zip(&colmap_scene.pairs) {
        let id: u32 = v.name.parse().unwrap();
        pair.push_str(&format!("{id}\n{}", p.len()));
        for &(j, s) in p {
            pair.push_str(&format!(" {} {s}", colmap_scene.views[j].name.parse::<u32>().unwrap()));
        }
        pair.push('\n');
    }
    std::fs::write(mvs.join("pair.txt"), pair).unwrap();
    let mvs_scene = Scene::open(&mvs, &SceneOptions::default()).unwrap();
    let v0c = view_of(&colmap_scene, "00000000").index;
    let v0m = view_of(&mvs_scene, "0").index;
    let names = |s: &Scene, i: usize| {
        s.pairs[i].iter().take(2).map(|&(j, _)| s.views[j].name.parse::<u32>().unwrap()).collect::<Vec<_>>()
    };
    assert_eq!(names(&colmap_scene, v0c), names(&mvs_scene, v0m));

    // Views 0, 1 and 2 by DTU id (COLMAP names are zero-padded, MVSNet names are the ids).
    let refs = |s: &Scene| -> String {
        (0u32..3)
            .map(|id| s.views.iter().find(|v| v.name.parse::<u32>() == Ok(id)).unwrap().index.to_string())
            .collect::<Vec<_>>()
            .join(",")
    };
    let out_c = f.project.join("fused_colmap.ply");
    let (secs_c, _) =
        run_engine(&f.project, &models, &refs(&colmap_scene), &out_c, &f.project.join("depth_colmap"));
    let out_m = f.project.join("fused_mvsnet.ply");
    let (secs_m, _) = run_engine(&mvs, &models, &refs(&mvs_scene), &out_m, &f.project.join("depth_mvsnet"));
    let cloud = cdsmvs::io::ply::read_ply(&out_c).unwrap();
    eprintln!(
        "cdsmvs-run: COLMAP scene {secs_c:.1} s ({} fused points), MVSNet layout {secs_m:.1} s; COLMAP itself {:.1} s",
        cloud.points.len(),
        f.colmap_seconds
    );
    assert!(
        cloud.points.len() > 500,
        "fused cloud of the COLMAP scene has only {} points",
        cloud.points.len()
    );

    let dc = read_pfm(&f.project.join("depth_colmap/00000000.pfm")).unwrap();
    let dm = read_pfm(&f.project.join("depth_mvsnet/00000000.pfm")).unwrap();
    let cc = read_pfm(&f.project.join("depth_colmap/00000000_conf3.pfm")).unwrap();
    let cm = read_pfm(&f.project.join("depth_mvsnet/00000000_conf3.pfm")).unwrap();
    assert_eq!(dc.dim(), dm.dim());
    let (rc, rm) = (colmap_scene.views[v0c].depth.unwrap(), mvs_scene.views[v0m].depth.unwrap());
    let (hc, wc) = cc.dim();
    let (h, w) = dc.dim();
    let texture = local_std(&grey(&colmap_scene.views[v0c].image_path, h, w), 4);
    let mut ratios: Vec<f64> = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let (a, b) = (f64::from(dc[[y, x]]), f64::from(dm[[y, x]]));
            let (ya, xa) = (y * hc / h, x * wc / w);
            let confident = cc[[ya, xa]] > 0.5 && cm[[ya, xa]] > 0.5;
            let inside = a > rc.min && a < rc.max.unwrap() && b > rm.min && b < rm.min + 192.0 * rm.interval;
            if confident && inside && texture[[y, x]] > 0.01 && a.is_finite() && b.is_finite() {
                ratios.push(a / b);
            }
        }
    }
    ratios.sort_by(f64::total_cmp);
    assert!(
        ratios.len() > h * w / 5,
        "only {} of {} pixels are valid in both depth maps",
        ratios.len(),
        h * w
    );
    let med = percentile(&ratios, 0.5);
    let spread = (percentile(&ratios, 0.9) - percentile(&ratios, 0.1)) / med;
    eprintln!(
        "depth ratio COLMAP/DTU over {} valid pixels ({:.0} %): median {med:.6}, (p90 - p10) / median = {:.3} %, (p75 - p25) / median = {:.3} %",
        ratios.len(),
        100.0 * ratios.len() as f64 / (h * w) as f64,
        100.0 * spread,
        100.0 * (percentile(&ratios, 0.75) - percentile(&ratios, 0.25)) / med
    );
    assert!(spread < 0.02, "the depth ratio spreads by {:.2} % (p90 - p10 over the median)", 100.0 * spread);
}
