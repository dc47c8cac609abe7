//! Per-image masks on the example scene (bundled models, 320x256, 3 views):
//!
//! * masks are found in `masks/` beside `images/` by both namings (`NAME.jpg.png`, `NAME.png`) or
//!   in the folder `--masks` names;
//! * a masked view has no depth in its mask and, outside it, the depth of the unmasked run (the
//!   network sees the whole image); the other views are unchanged;
//! * no fused point of a masked run projects into the masked region of its own view (the unmasked
//!   run has hundreds there: 265 of 1358);
//! * the depth store hashes the reference's mask: a changed mask recomputes that view only, and
//!   records of unmasked views are byte-identical to those of a run without masks; `fuse` refuses
//!   a store whose masks changed;
//! * wrong size, unreadable, no match at all, a missing `--masks` folder: named errors; images
//!   without a mask are unmasked with a warning naming them.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use cdsmvs::engine::{Engine, EngineOptions, Resolution};
use cdsmvs::fusion::{fuse, FusionMethod, GipumaOptions};
use cdsmvs::io::models::ModelSet;
use cdsmvs::pipeline::{estimate_view, fusion_view};
use cdsmvs::scene::mask::resize_mask;
use cdsmvs::scene::{MaskSource, Scene, SceneOptions};
use ndarray::Array2;

fn example() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("examples/synthetic")
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

/// 0 (masked) inside the rectangle `x0..x1, y0..y1` of a 640x512 image, 255 elsewhere.
fn rect_mask(x0: u32, x1: u32, y0: u32, y1: u32) -> image::GrayImage {
    image::GrayImage::from_fn(640, 512, |x, y| {
        image::Luma([if (x0..x1).contains(&x) && (y0..y1).contains(&y) { 0 } else { 255 }])
    })
}

/// The example scene with masks for views 0 (`00000000.jpg.png`) and 2 (`00000002.png`).
fn masked_scene(dir: &Path) -> PathBuf {
    let scene = dir.join("scene");
    copy_dir(&example(), &scene);
    std::fs::create_dir_all(scene.join("masks")).unwrap();
    rect_mask(160, 480, 100, 400).save(scene.join("masks/00000000.jpg.png")).unwrap();
    rect_mask(0, 320, 0, 512).save(scene.join("masks/00000002.png")).unwrap();
    scene
}

fn engine() -> Engine {
    let models = ModelSet::open(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models")).unwrap();
    Engine::new(
        models,
        EngineOptions {
            resolution: Resolution::MaxSize(320),
            views: 3,
            ort_library: common::ort_library(),
            ..Default::default()
        },
    )
    .unwrap()
}

#[test]
fn masked_pixels_give_no_depth_and_no_points() {
    let tmp = tempfile::tempdir().unwrap();
    let scene_dir = masked_scene(tmp.path());
    let masked = Scene::open(&scene_dir, &SceneOptions::default()).unwrap();
    let plain = Scene::open(example(), &SceneOptions::default()).unwrap();
    assert_eq!(masked.views[0].mask, Some(MaskSource::File(scene_dir.join("masks/00000000.jpg.png"))));
    assert_eq!(masked.views[2].mask, Some(MaskSource::File(scene_dir.join("masks/00000002.png"))));
    assert!(masked.views.iter().enumerate().all(|(i, v)| v.mask.is_some() == (i == 0 || i == 2)));

    let engine = engine();
    let method = FusionMethod::Gipuma(GipumaOptions::default());
    let mut views = [Vec::new(), Vec::new()];
    let mut masks: Vec<Option<Array2<bool>>> = Vec::new();
    for r in 0..plain.views.len() {
        let (pp, pe) = estimate_view(&engine, &plain, r).unwrap();
        let (mp, me) = estimate_view(&engine, &masked, r).unwrap();
        assert!(pp.mask.is_none());
        assert_eq!(pp.images, mp.images, "view {r}: the network sees the whole image");
        let (h, w) = me.depth.dim();
        let m = masked.views[r].load_mask().unwrap().map(|m| resize_mask(&m, h, w).unwrap());
        assert_eq!(mp.mask, m);
        match &m {
            None => assert_eq!(me.depth, pe.depth, "view {r}: unmasked views are unchanged"),
            Some(m) => {
                let inside = m.iter().filter(|&&v| v).count();
                assert!(inside > 0);
                for ((d, p), &k) in me.depth.iter().zip(pe.depth.iter()).zip(m.iter()) {
                    if k {
                        assert_eq!(*d, 0.0, "view {r}: depth in the mask");
                    } else {
                        assert_eq!(d, p, "view {r}: depth outside the mask changed");
                    }
                }
            }
        }
        masks.push(m);
        views[0].push(fusion_view(&plain, &pp, &pe).unwrap());
        views[1].push(fusion_view(&masked, &mp, &me).unwrap());
    }
    let clouds: Vec<_> = views.iter().map(|v| fuse(v, None, &method).unwrap()).collect();
    // Points that project into the mask of their own view.
    let in_own_mask = |cloud: &cdsmvs::fusion::FusedCloud, fviews: &[cdsmvs::fusion::FusionView]| {
        cloud
            .points
            .iter()
            .zip(&cloud.origins)
            .filter(|(p, o)| {
                let v = o.view as usize;
                let Some(m) = &masks[v] else { return false };
                let x = nalgebra::Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                let (u, vv, z) = fviews[v].camera.project(&x);
                let (h, w) = m.dim();
                let (col, row) = (u.round(), vv.round());
                z > 0.0
                    && col >= 0.0
                    && row >= 0.0
                    && (col as usize) < w
                    && (row as usize) < h
                    && m[[row as usize, col as usize]]
            })
            .count()
    };
    let before = in_own_mask(&clouds[0], &views[0]);
    let after = in_own_mask(&clouds[1], &views[1]);
    eprintln!(
        "fused points: unmasked {} ({before} in their view's mask), masked {} ({after} in their view's mask)",
        clouds[0].len(),
        clouds[1].len()
    );
    assert!(before > 100, "the unmasked run has points there ({before})");
    assert_eq!(after, 0, "points of the masked run in the mask of their own view");
    assert!(clouds[1].len() < clouds[0].len());
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"))
}

fn run(cmd: &mut Command) -> Output {
    cmd.output().expect("run cdsmvs-run")
}

fn ok(cmd: &mut Command) -> String {
    let o = run(cmd);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "failed:\n{err}");
    err
}

fn fails(cmd: &mut Command) -> String {
    let o = run(cmd);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "expected failure:\n{err}");
    assert!(!err.contains("panicked"), "panic:\n{err}");
    err
}

fn estimate(scene: &Path, work: &Path) -> Command {
    let mut c = bin();
    c.arg("estimate").arg(scene).arg("--work").arg(work).args([
        "--max-size",
        "320",
        "--views",
        "3",
        "--threads",
        "1",
    ]);
    c
}

fn count(text: &str, what: &str) -> usize {
    let line = text.lines().find(|l| l.contains("skipped (record matches)")).expect("summary line");
    let i = line.find(what).unwrap_or_else(|| panic!("{what:?} in {line}"));
    let num: String = line[..i].trim_end().chars().rev().take_while(|c| c.is_ascii_digit()).collect();
    num.chars().rev().collect::<String>().parse().unwrap()
}

#[test]
fn store_hashes_masks_and_bad_masks_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = masked_scene(tmp.path());
    let (work, plain_work) = (tmp.path().join("w"), tmp.path().join("plain"));
    ok(&mut estimate(&scene, &work));
    ok(&mut estimate(&example(), &plain_work));
    // Records of unmasked views are those of a run without masks, byte for byte.
    for stem in ["00000001", "00000003"] {
        let a = std::fs::read(work.join(format!("records/{stem}.json"))).unwrap();
        let b = std::fs::read(plain_work.join(format!("records/{stem}.json"))).unwrap();
        assert_eq!(a, b, "record {stem}");
    }
    let rec = std::fs::read_to_string(work.join("records/00000000.json")).unwrap();
    assert!(rec.contains("mask_sha256"), "{rec}");
    // The same mask again: nothing to do. A changed mask: that view only.
    let e = ok(&mut estimate(&scene, &work));
    assert_eq!(count(&e, "skipped"), 7, "{e}");
    rect_mask(160, 481, 100, 400).save(scene.join("masks/00000000.jpg.png")).unwrap();
    let fused = tmp.path().join("f.ply");
    let mut f = bin();
    f.arg("fuse").arg(&scene).arg("--work").arg(&work).arg("--out").arg(&fused).arg("-q");
    let err = fails(&mut f);
    assert!(err.contains("view 0:") && err.contains("mask changed"), "{err}");
    let e = ok(estimate(&scene, &work).arg("-v"));
    assert_eq!((count(&e, "recomputed"), count(&e, "skipped")), (1, 6), "{e}");
    assert!(e.contains("its mask changed"), "{e}");
    ok(&mut f);
    // --masks DIR: the masks of another folder (here: the same files elsewhere).
    let elsewhere = tmp.path().join("elsewhere");
    copy_dir(&scene.join("masks"), &elsewhere);
    let plain_copy = tmp.path().join("plain_scene");
    copy_dir(&example(), &plain_copy);
    let e = ok(estimate(&plain_copy, &work).arg("--masks").arg(&elsewhere));
    assert_eq!(count(&e, "skipped"), 7, "{e}");

    // One-shot: masked pixels have depth 0 in the PFM.
    let out = tmp.path().join("oneshot");
    std::fs::create_dir_all(&out).unwrap();
    ok(bin()
        .arg(&scene)
        .args(["--max-size", "320", "--views", "3", "--refs", "0,1,2", "-q"])
        .arg("--out")
        .arg(out.join("f.ply"))
        .arg("--depth-dir")
        .arg(out.join("d")));
    let d = cdsmvs::io::depth_maps::read_pfm(&out.join("d/00000000.pfm")).unwrap();
    // The mask covers x 160..481, y 100..400 of 640x512: at 320x256, x 80..240, y 50..200.
    assert!(d.slice(ndarray::s![52..198, 82..238]).iter().all(|&v| v == 0.0));
    assert!(d.iter().filter(|&&v| v > 0.0).count() > d.len() / 2);

    // Errors.
    let bad = tmp.path().join("bad");
    copy_dir(&scene, &bad);
    image::GrayImage::new(320, 256).save(bad.join("masks/00000000.jpg.png")).unwrap();
    let err = fails(
        bin()
            .arg(&bad)
            .args(["--max-size", "320", "--views", "3", "--refs", "0", "-q"])
            .arg("--out")
            .arg(tmp.path().join("x.ply")),
    );
    assert!(err.contains("00000000.jpg.png") && err.contains("320x256") && err.contains("640x512"), "{err}");
    std::fs::write(bad.join("masks/00000000.jpg.png"), b"not a png").unwrap();
    let err = fails(
        bin()
            .arg(&bad)
            .args(["--max-size", "320", "--views", "3", "--refs", "0", "-q"])
            .arg("--out")
            .arg(tmp.path().join("x.ply")),
    );
    assert!(err.contains("00000000.jpg.png") && err.contains("mask cannot be read"), "{err}");
    // A folder that matches no image; a --masks folder that does not exist.
    let none = tmp.path().join("none");
    std::fs::create_dir_all(&none).unwrap();
    rect_mask(0, 1, 0, 1).save(none.join("img_0.png")).unwrap();
    let err = fails(estimate(&plain_copy, &tmp.path().join("w3")).arg("--masks").arg(&none));
    assert!(err.contains("no mask matches any image") && err.contains("00000000.jpg.png"), "{err}");
    let err =
        fails(estimate(&plain_copy, &tmp.path().join("w3")).arg("--masks").arg(tmp.path().join("missing")));
    assert!(err.contains("--masks") && err.contains("is not a folder"), "{err}");
    // Images without a mask: a warning names them.
    let e = ok(&mut estimate(&scene, &work));
    assert!(e.contains("no mask for 5 of 7 images (1, 3, 4, 5, 6)"), "{e}");
}
