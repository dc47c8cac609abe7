//! Our undistortion against the real `colmap image_undistorter` (3.8, its defaults): for one
//! camera of each supported distortion model, the output camera (size, focal lengths, principal
//! point) is exactly COLMAP's, and the undistorted image is COLMAP's within 1 grey level (mean
//! difference about 0.09).
//!
//! Needs `colmap` on PATH and `../shared/data/dtu_scan24` (the photograph); skips with a reason
//! when one is missing, except under `CI=true`, where that fails.

#[path = "common/colmap_tool.rs"]
mod colmap_tool;
mod common;

use std::collections::BTreeMap;

use cdsmvs::io::images::load_rgb8;
use cdsmvs::scene::colmap::undistort::{LensCamera, UndistortOptions, Undistortion};
use cdsmvs::scene::colmap::{CameraModel, ColmapCamera, ColmapImage, ColmapModel};

const W: u64 = 400;
const H: u64 = 300;

/// Realistic parameters of each model for a 400x300 image (f 250-360 px, cx cy off-centre).
fn cameras() -> Vec<(CameraModel, Vec<f64>)> {
    use CameraModel::*;
    vec![
        (SimpleRadial, vec![350.0, 200.0, 150.0, -0.1]),
        (Radial, vec![350.0, 201.0, 151.0, -0.1, 0.02]),
        (OpenCv, vec![350.0, 360.0, 200.0, 150.0, -0.08, 0.01, 0.001, -0.002]),
        (FullOpenCv, vec![350.0, 360.0, 200.0, 150.0, -0.08, 0.01, 0.001, -0.002, 0.001, 0.01, 0.002, 0.001]),
        (OpenCvFisheye, vec![250.0, 255.0, 200.0, 150.0, 0.05, -0.01, 0.002, 0.0005]),
        (SimpleRadialFisheye, vec![250.0, 203.0, 148.0, 0.05]),
        (RadialFisheye, vec![250.0, 200.0, 150.0, 0.05, -0.01]),
        (
            ThinPrismFisheye,
            vec![250.0, 255.0, 200.0, 150.0, 0.05, -0.01, 0.001, -0.001, 0.002, 0.0005, 0.001, -0.001],
        ),
        // A pincushion lens (the view shrinks).
        (SimpleRadial, vec![300.0, 200.0, 150.0, 0.08]),
    ]
}

#[test]
fn cameras_and_images_match_colmap_image_undistorter() {
    let Some(dtu) = common::shared_file("data/dtu_scan24") else { return };
    let Some(()) = colmap_tool::require_colmap() else { return };
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("colmap_undistort");
    let _ = std::fs::remove_dir_all(&dir);
    let (images, sparse, out) = (dir.join("images"), dir.join("sparse"), dir.join("dense"));
    std::fs::create_dir_all(&images).unwrap();
    let photo = image::open(dtu.join("images/00000000.jpg")).unwrap().to_rgb8();
    let photo = image::imageops::resize(&photo, W as u32, H as u32, image::imageops::FilterType::Triangle);
    let mut model = ColmapModel::default();
    for (i, (m, params)) in cameras().into_iter().enumerate() {
        let id = i as u32 + 1;
        let name = format!("im{id}.png");
        photo.save(images.join(&name)).unwrap();
        model.cameras.insert(id, ColmapCamera { id, model: m, width: W, height: H, params });
        model.images.insert(
            id,
            ColmapImage {
                id,
                qvec: [1.0, 0.0, 0.0, 0.0],
                tvec: [0.0, 0.0, 0.0],
                camera_id: id,
                name,
                points2d: Vec::new(),
            },
        );
    }
    model.points = BTreeMap::new();
    model.write_text(&sparse).unwrap();
    colmap_tool::run_colmap(
        &[
            "image_undistorter",
            "--image_path",
            images.to_str().unwrap(),
            "--input_path",
            sparse.to_str().unwrap(),
            "--output_path",
            out.to_str().unwrap(),
        ],
        &dir.join("image_undistorter.log"),
    );
    let theirs = ColmapModel::read(&out.join("sparse")).unwrap();
    let raw = load_rgb8(&images.join("im1.png")).unwrap();
    for (id, cam) in &model.cameras {
        let t = &theirs.cameras[id];
        assert_eq!(t.model, CameraModel::Pinhole);
        let lens = LensCamera::from_colmap(cam).unwrap();
        let mine = lens.undistorted(&UndistortOptions::default()).unwrap();
        let what = format!("camera {id} ({} {:?})", cam.model.name(), cam.params);
        assert_eq!((u64::from(mine.width), u64::from(mine.height)), (t.width, t.height), "{what}");
        for (a, b) in [mine.fx, mine.fy, mine.cx, mine.cy].iter().zip(&t.params) {
            assert!(
                (a - b).abs() <= 1e-9 * b.abs().max(1.0),
                "{what}: ours {mine:?}, COLMAP's {:?}",
                t.params
            );
        }
        // The images: bilinear resampling of the same points, up to rounding.
        let ours = Undistortion { source: lens, target: mine }.image(&raw);
        let name = &model.images[id].name;
        let colmap_img = load_rgb8(&out.join("images").join(name)).unwrap();
        assert_eq!(ours.dim(), colmap_img.dim(), "{what}");
        let diffs: Vec<u8> = ours.iter().zip(colmap_img.iter()).map(|(a, b)| a.abs_diff(*b)).collect();
        let mean = diffs.iter().map(|&d| f64::from(d)).sum::<f64>() / diffs.len() as f64;
        let over1 = diffs.iter().filter(|&&d| d > 1).count() as f64 / diffs.len() as f64;
        let max = diffs.iter().copied().max().unwrap_or(0);
        eprintln!(
            "{what}: {}x{} -> {}x{}; image vs COLMAP's: mean |d| {mean:.4}, {:.4} % above 1, max {max}",
            W,
            H,
            mine.width,
            mine.height,
            over1 * 100.0
        );
        assert!(mean < 0.15 && max <= 1, "{what}: mean |d| {mean}, max {max}");
    }
}
