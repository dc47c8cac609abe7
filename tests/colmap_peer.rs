//! COLMAP as the peer: `colmap stereo_fusion` (3.8) must read the dense workspace written by
//! `write_colmap_workspace` from a synthetic sphere and fuse it onto the sphere, with colours from
//! our images and normals from our normal maps.
//!
//! Runs when `colmap` is on PATH; otherwise it skips with a message, except under `CI=true`, where
//! a missing `colmap` is a failure (CI installs it).

use std::path::{Path, PathBuf};
use std::process::Command;

use cdsmvs::fusion::synthetic::{
    cap_cameras, intrinsics, render_view, texture_color, RenderOptions, Surface,
};
use cdsmvs::fusion::{fuse_gipuma, GipumaOptions};
use cdsmvs::io::colmap_workspace::{write_colmap_workspace, ColmapWorkspaceOptions};
use cdsmvs::io::ply::read_ply;
use nalgebra::Vector3;

const INTERVAL: f64 = 0.02;

fn find_on_path(name: &str) -> Option<PathBuf> {
    std::env::var_os("PATH")
        .map(|p| std::env::split_paths(&p).map(|d| d.join(name)).find(|c| c.is_file()))
        .unwrap_or(None)
}

fn colmap() -> Option<PathBuf> {
    match find_on_path("colmap") {
        Some(p) => Some(p),
        None if std::env::var("CI").map(|v| v == "true").unwrap_or(false) => {
            panic!("colmap is not on PATH under CI=true (.ci/run installs it with apt-get install colmap)")
        }
        None => {
            eprintln!("skipping colmap_peer: `colmap` is not on PATH (apt-get install colmap to run it)");
            None
        }
    }
}

fn run_fusion(colmap: &Path, workspace: &Path, out: &Path) {
    let output = Command::new(colmap)
        .env("QT_QPA_PLATFORM", "offscreen")
        .args(["stereo_fusion", "--workspace_path"])
        .arg(workspace)
        .args(["--workspace_format", "COLMAP", "--input_type", "geometric", "--output_path"])
        .arg(out)
        .args(["--StereoFusion.num_threads", "2"])
        .output()
        .expect("run colmap");
    let log =
        format!("{}\n{}", String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr));
    assert!(output.status.success(), "colmap stereo_fusion failed ({}):\n{log}", output.status);
    assert!(out.is_file(), "colmap wrote no {}:\n{log}", out.display());
}

#[test]
fn colmap_stereo_fusion_reads_our_workspace() {
    let Some(colmap) = colmap() else {
        return;
    };
    let sphere = Surface::Sphere { center: Vector3::zeros(), radius: 1.0 };
    let (w, h) = (160usize, 120usize);
    let k = intrinsics(200.0, (w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let cams = cap_cameras(k, Vector3::zeros(), 5.0, 20.0, &[70.0], 5);
    let views: Vec<_> = cams
        .iter()
        .enumerate()
        .map(|(i, c)| {
            render_view(&format!("{i:08}"), i as u64, c, w, h, &[sphere], &RenderOptions::default())
        })
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let ws = write_colmap_workspace(dir.path(), &views, &ColmapWorkspaceOptions::default()).unwrap();
    assert!(ws.num_sparse_points > 0);
    let out = dir.path().join("fused.ply");
    run_fusion(&colmap, dir.path(), &out);

    let peer = read_ply(&out).unwrap();
    assert!(peer.points.len() > 1000, "COLMAP fused only {} points", peer.points.len());
    let normals = peer.normals.expect("COLMAP writes normals");
    let colors = peer.colors.expect("COLMAP writes colours");

    let ours = fuse_gipuma(&views, None, &GipumaOptions::default()).unwrap();
    let mut within_half = 0usize;
    let mut color_err = 0.0f64;
    let mut covered = 0usize;
    for (i, p) in peer.points.iter().enumerate() {
        let v = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        // COLMAP takes the median of all pixels within 2 px: on a sphere that sits slightly inside.
        let off = (v.norm() - 1.0).abs();
        assert!(off < INTERVAL, "COLMAP point {i} is {off} from the sphere");
        within_half += (off < 0.5 * INTERVAL) as usize;
        let n = Vector3::new(normals[i][0] as f64, normals[i][1] as f64, normals[i][2] as f64);
        assert!(n.dot(&v.normalize()) > 10f64.to_radians().cos(), "normal of point {i}: {n:?} at {v:?}");
        let t = texture_color(&v);
        color_err += (0..3).map(|c| (colors[i][c] as f64 - t[c] as f64).abs()).sum::<f64>() / 3.0;
        // Our cloud covers the same surface (except grazing parts, where the disparity check of
        // Gipuma fusion is stricter than COLMAP's): a point of ours within two pixel footprints.
        let nearest = ours
            .points
            .iter()
            .map(|q| (Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64) - v).norm())
            .fold(f64::INFINITY, f64::min);
        covered += (nearest < 0.05) as usize;
    }
    let n = peer.points.len();
    assert!(within_half * 100 >= n * 95, "only {within_half} of {n} COLMAP points within half an interval");
    assert!(covered * 100 >= n * 95, "only {covered} of {n} COLMAP points near a point of ours");
    // Colours come from our PNGs in RGB order (a swapped channel order would be far off).
    assert!(color_err / (n as f64) < 8.0, "mean colour error {}", color_err / n as f64);
}
