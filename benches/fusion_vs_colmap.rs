//! Our Gipuma fusion against `colmap stereo_fusion` on the same 49 depth maps at 1600 x 1200 (the
//! scene of `benches/fusion.rs`), one run, one JSON line:
//!
//! `cargo bench --bench fusion_vs_colmap` (needs `colmap` on PATH; `apt-get install colmap`).
//!
//! Both fuse every view against all others with matching thresholds: 2 agreeing views
//! (`min_num_pixels 3`), no normal check, 1 px reprojection, and COLMAP's relative depth error set
//! to our 0.1 px disparity threshold at the closest pair's baseline. Our time is the median of 3
//! runs of `fuse_gipuma` in this process; COLMAP's is the wall time of its process, and the sum of
//! its per-image fusion times (without reading the workspace).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use cdsmvs::fusion::synthetic::dtu_like_cap;
use cdsmvs::fusion::{fuse_gipuma, GipumaOptions};
use cdsmvs::io::colmap_workspace::{write_colmap_workspace, ColmapWorkspaceOptions};

fn colmap() -> Option<PathBuf> {
    std::env::var_os("PATH")
        .and_then(|p| std::env::split_paths(&p).map(|d| d.join("colmap")).find(|c| c.is_file()))
}

/// The sum of `Fusing image [i/n] with index k in S s (N points)` times.
fn colmap_fusing_seconds(log: &str) -> f64 {
    log.lines()
        .filter(|l| l.starts_with("Fusing image"))
        .filter_map(|l| {
            let rest = &l[l.find(" in ")? + 4..];
            rest[..rest.find('s')?].trim().parse::<f64>().ok()
        })
        .sum()
}

/// Vertex count from a PLY header.
fn ply_vertices(path: &Path) -> std::io::Result<usize> {
    let bytes = std::fs::read(path)?;
    let end = bytes.windows(10).position(|w| w == b"end_header").unwrap_or(bytes.len());
    let header = String::from_utf8_lossy(&bytes[..end]);
    Ok(header
        .lines()
        .find_map(|l| l.strip_prefix("element vertex ").and_then(|n| n.trim().parse().ok()))
        .unwrap_or(0))
}

fn main() {
    // `cargo bench` passes `--bench`; nothing else is accepted.
    let Some(colmap) = colmap() else {
        eprintln!("skipping: `colmap` is not on PATH (apt-get install colmap)");
        return;
    };
    let views = dtu_like_cap(1600, 1200);
    let opts = GipumaOptions::default();

    let mut ours = Vec::new();
    let mut points = 0;
    for _ in 0..3 {
        let t = Instant::now();
        let cloud = fuse_gipuma(&views, None, &opts).expect("gipuma fusion");
        ours.push(t.elapsed().as_secs_f64());
        points = cloud.points.len();
    }
    ours.sort_by(f64::total_cmp);

    // Our disparity threshold as a relative depth error at the closest pair: 0.1 d / (f b).
    let f = views[0].camera.k[(0, 0)];
    let centers: Vec<_> = views.iter().map(|v| v.camera.center()).collect();
    let min_baseline = centers
        .iter()
        .enumerate()
        .flat_map(|(i, a)| centers.iter().skip(i + 1).map(move |b| (a - b).norm()))
        .fold(f64::INFINITY, f64::min);
    let depth = centers[0].norm();
    let max_depth_error = f64::from(opts.disp_thresh) * depth / (f * min_baseline);

    let tmp = tempfile::tempdir().expect("temporary folder");
    let ws = write_colmap_workspace(tmp.path(), &views, &ColmapWorkspaceOptions::default())
        .expect("write the COLMAP workspace");
    drop(views);
    let out = tmp.path().join("colmap.ply");
    let t = Instant::now();
    let o = Command::new(&colmap)
        .env("QT_QPA_PLATFORM", "offscreen")
        .args(["stereo_fusion", "--workspace_path"])
        .arg(&ws.root)
        .args(["--workspace_format", "COLMAP", "--input_type", "geometric", "--output_path"])
        .arg(&out)
        .args(["--StereoFusion.min_num_pixels", "3", "--StereoFusion.max_normal_error", "180"])
        .args(["--StereoFusion.max_reproj_error", "1", "--StereoFusion.max_depth_error"])
        .arg(format!("{max_depth_error:.6}"))
        .output()
        .expect("run colmap");
    let colmap_s = t.elapsed().as_secs_f64();
    let log = format!("{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    if !o.status.success() {
        eprintln!("colmap stereo_fusion failed ({}):\n{log}", o.status);
        std::process::exit(1);
    }
    let colmap_points = ply_vertices(&out).expect("read COLMAP's PLY");
    println!(
        "{{\"bench\": \"fusion_vs_colmap\", \"views\": 49, \"size\": \"1600x1200\", \"ours_s\": {:.3}, \
         \"colmap_s\": {colmap_s:.3}, \"colmap_fusing_s\": {:.3}, \"time_ratio\": {:.4}, \"ours_points\": {points}, \
         \"colmap_points\": {colmap_points}, \"max_depth_error\": {max_depth_error:.6}, \"threads\": {}}}",
        ours[1],
        colmap_fusing_seconds(&log),
        ours[1] / colmap_s,
        rayon::current_num_threads()
    );
}
