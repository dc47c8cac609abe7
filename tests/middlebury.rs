//! Middlebury scenes (`*_par.txt` + README bounding box): parsing, depth ranges and volume from the
//! box or the frustum overlap, view selection from the camera geometry, and `cdsmvs-run` on
//! templeRing (the project's weights and the published ones in `build/official`) and dino (the
//! published ones); skipped without them or without `../shared`, failed under `CI=true`.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use cdsmvs::scene::middlebury::{parse_bounding_box, parse_par, read_bounding_box, BoundingBox};
use cdsmvs::scene::{detect, Scene, SceneKind, SceneOptions};
use common::{official_models, shared_file};
use nalgebra::Vector3;

const TEMPLE_BOX: ([f64; 3], [f64; 3]) = ([-0.023121, -0.038009, -0.091940], [0.078626, 0.121636, -0.017395]);
const DINO_BOX: ([f64; 3], [f64; 3]) = ([-0.041897, 0.001126, -0.037845], [0.030897, 0.088227, 0.035495]);

fn bbox(b: ([f64; 3], [f64; 3])) -> BoundingBox {
    BoundingBox { min: Vector3::from(b.0), max: Vector3::from(b.1) }
}

#[test]
fn parses_par_files_and_bounding_boxes() {
    let p = Path::new("x_par.txt");
    let line = "a.png 100 0 32 0 100 24 0 0 1 1 0 0 0 1 0 0 0 1 0.1 0.2 0.3";
    let e = parse_par(&format!("1\n{line}\n"), p).unwrap();
    assert_eq!(e.len(), 1);
    assert_eq!(e[0].name, "a.png");
    assert_eq!(e[0].camera.k[(0, 2)], 32.0);
    assert_eq!(e[0].camera.translation(), Vector3::new(0.1, 0.2, 0.3));
    // Without the count line too.
    assert_eq!(parse_par(&format!("{line}\n{}\n", line.replace("a.png", "b.png")), p).unwrap().len(), 2);
    let msg = parse_par(&format!("2\n{line}\n"), p).unwrap_err().to_string();
    assert!(msg.starts_with("x_par.txt:1:") && msg.contains("declares 2"), "{msg}");
    let msg = parse_par(&format!("1\n{}\n", &line[..line.len() - 4]), p).unwrap_err().to_string();
    assert!(msg.starts_with("x_par.txt:2:") && msg.contains("22 fields"), "{msg}");
    let msg = parse_par(&format!("1\n{}\n", line.replace(" 1 0 0 0 1 0 0 0 1 ", " 1 0 0 0 2 0 0 0 1 ")), p)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("not a rotation"), "{msg}");
    let msg = parse_par(&format!("{line}\n{line}\n"), p).unwrap_err().to_string();
    assert!(msg.contains("second time"), "{msg}");

    let b = parse_bounding_box("The box is\n(1 -2 3.5)\n(0.5, 4, -1)\n(9 9 9)\n").unwrap();
    assert_eq!(b.min, Vector3::new(0.5, -2.0, -1.0));
    assert_eq!(b.max, Vector3::new(1.0, 4.0, 3.5));
    assert!(parse_bounding_box("(lat, lon) and (1 2 3)").is_none());
}

fn shared_dir(rel: &str) -> Option<PathBuf> {
    shared_file(rel)
}

#[test]
fn real_folders_open_with_box_ranges_and_ring_neighbours() {
    let (Some(temple), Some(dino)) =
        (shared_dir("data/middlebury/templeRing"), shared_dir("data/middlebury/dino"))
    else {
        return;
    };
    assert_eq!(detect(&temple).unwrap(), SceneKind::Middlebury);
    assert_eq!(read_bounding_box(&temple).unwrap(), Some(bbox(TEMPLE_BOX)));
    assert_eq!(read_bounding_box(&dino).unwrap(), Some(bbox(DINO_BOX)));

    let t = Scene::open(&temple, &SceneOptions::default()).unwrap();
    // 47 cameras listed, 19 images present.
    assert_eq!(t.views.len(), 19);
    assert_eq!(t.views[0].name, "templeR0013");
    assert_eq!((t.views[0].width, t.views[0].height), (640, 480));
    // The par file itself opens the same scene.
    let t2 = Scene::open(temple.join("templeR_par.txt"), &SceneOptions::default()).unwrap();
    assert_eq!(t2.pairs, t.pairs);
    let b = bbox(TEMPLE_BOX);
    // The volume fused points are kept in: the box and the default 2 % margin.
    assert_eq!(t.volume, Some(b.expanded(0.02)));
    for (v, p) in t.views.iter().zip(&t.pairs) {
        let r = v.depth.unwrap();
        for c in b.corners() {
            let z = v.camera.project(&c).2;
            assert!(r.min < z && z < r.max.unwrap(), "view {}: corner depth {z} outside {r:?}", v.name);
        }
        assert!(!p.is_empty(), "view {} has no sources", v.name);
    }
    // On the ring the best two sources of a view are its neighbours (two views either side).
    for i in 2..17 {
        let top: Vec<usize> = t.pairs[i].iter().take(2).map(|x| x.0).collect();
        assert!(top.iter().all(|&j| j.abs_diff(i) <= 2), "view {i}: {:?}", t.pairs[i]);
    }

    let d = Scene::open(&dino, &SceneOptions::default()).unwrap();
    assert_eq!(d.views.len(), 48);
    assert!(d.pairs.iter().all(|p| !p.is_empty()));

    // Without the box: the frustum overlap still brackets the object.
    let opts = SceneOptions { use_bounding_box: false, ..Default::default() };
    for (dir, bx) in [(&temple, TEMPLE_BOX), (&dino, DINO_BOX)] {
        let s = Scene::open(dir, &opts).unwrap();
        assert_eq!(s.volume, None);
        let centre = bbox(bx).centre();
        let mut widths = Vec::new();
        for v in &s.views {
            let r = v.depth.unwrap();
            let z = v.camera.project(&centre).2;
            assert!(
                r.min < z && z < r.max.unwrap(),
                "{}: view {}: centre depth {z} outside {r:?}",
                dir.display(),
                v.name
            );
            widths.push((r.max.unwrap() - r.min) / z);
        }
        widths.sort_by(f64::total_cmp);
        eprintln!(
            "{}: frustum-overlap ranges span {:.2} .. {:.2} of the centre depth",
            dir.display(),
            widths[0],
            widths[widths.len() - 1]
        );
        assert!(widths[widths.len() / 2] < 2.0);
    }
}

/// Runs `cdsmvs-run` on a scene (default fusion and depth masks; `models` `None`: its default) and
/// returns the fused cloud.
fn run(scene: &Path, models: Option<&Path>, refs: &str, out: &Path) -> cdsmvs::io::ply::PlyData {
    let t = std::time::Instant::now();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"));
    cmd.arg(scene).args(["--max-size", "640", "--views", "3", "--refs", refs]).arg("--out").arg(out);
    if let Some(m) = models {
        cmd.arg("--models").arg(m);
    }
    let o = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "cdsmvs-run {} failed:\n{err}", scene.display());
    let cloud = cdsmvs::io::ply::read_ply(out).unwrap();
    eprintln!(
        "{}: {} fused points in {:.1} s",
        scene.display(),
        cloud.points.len(),
        t.elapsed().as_secs_f64()
    );
    cloud
}

/// Checks a fused cloud against the published box: at least `min_points` points, at least `need`
/// of all of them inside the box, and of the object's own points (told apart as the README's
/// silhouette recipe does: colour above 0.19 of full scale, mean of RGB).
fn check_inside_box(
    name: &str,
    cloud: &cdsmvs::io::ply::PlyData,
    bx: ([f64; 3], [f64; 3]),
    min_points: usize,
    need: f64,
) {
    let pts = &cloud.points;
    assert!(pts.len() > min_points, "{name}: only {} fused points", pts.len());
    let colors = cloud.colors.as_ref().expect("the fused cloud has colours");
    let object: Vec<bool> = colors
        .iter()
        .map(|c| (f64::from(c[0]) + f64::from(c[1]) + f64::from(c[2])) / 3.0 > 0.19 * 255.0)
        .collect();
    let b = bbox(bx);
    let frac = |only_object: bool| {
        let sel: Vec<&[f32; 3]> =
            pts.iter().zip(&object).filter(|(_, &o)| o || !only_object).map(|(p, _)| p).collect();
        sel.iter()
            .filter(|p| b.contains(&Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))))
            .count() as f64
            / sel.len().max(1) as f64
    };
    let (all, obj) = (frac(false), frac(true));
    eprintln!(
        "{name}: inside the published box: {:.2} % of all {} points, {:.2} % of the {} object points",
        100.0 * all,
        pts.len(),
        100.0 * obj,
        object.iter().filter(|&&o| o).count()
    );
    assert!(all >= need, "{name}: only {:.2} % of all points inside the box", 100.0 * all);
    assert!(obj >= need, "{name}: only {:.2} % of the object's points inside the box", 100.0 * obj);
}

/// Six neighbouring views of each object with the default fusion and depth masks. Around the
/// objects lie real surfaces outside their boxes (the black cloth the temple stands on, a curtain);
/// the scene's volume (the box grown 2 %) and the range-end mask keep them out, so at least 95 %
/// of all fused points must lie inside the published box, with the project's weights (what
/// `cdsmvs-run` uses by default) and with the published ones.
#[test]
fn temple_and_dino_fuse_inside_their_boxes() {
    let (Some(temple), Some(dino)) =
        (shared_dir("data/middlebury/templeRing"), shared_dir("data/middlebury/dino"))
    else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let cloud = run(&temple, None, "6,7,8,9,10,11", &tmp.path().join("temple_ours.ply"));
    check_inside_box("templeRing (our weights)", &cloud, TEMPLE_BOX, 1000, 0.95);

    let Some(models) = official_models() else {
        return;
    };
    for (name, dir, bx, refs) in
        [("templeRing", &temple, TEMPLE_BOX, "6,7,8,9,10,11"), ("dino", &dino, DINO_BOX, "20,21,22,23,24,25")]
    {
        let cloud = run(dir, Some(&models), refs, &tmp.path().join(format!("{name}.ply")));
        check_inside_box(name, &cloud, bx, 10_000, 0.95);
    }
}
