//! Our fusion against COLMAP's on the same depth maps (acceptance of the fusion issue).
//!
//! `cdsmvs-run` estimates depth maps for six overlapping views of DTU scan 24 (views 0, 1, 2, 9, 10
//! and 11: each one's best neighbours in pair.txt are mostly among the others) at 640x512 with the
//! published weights, fuses them (Gipuma fusion, CLI defaults) and writes a COLMAP dense workspace
//! from the same depth maps. `colmap stereo_fusion` (3.8) then fuses that workspace, and the two
//! clouds must agree:
//!
//! * point counts within a factor of 2;
//! * symmetric mean nearest-neighbour distance (mean over our points of the distance to the nearest
//!   COLMAP point, the same the other way round, the two averaged) below 2 depth intervals (DTU's
//!   2.5 mm times the interval scale 1.06).
//!
//! COLMAP's options mirror ours (see [`COLMAP_OPTIONS`]); COLMAP with its default options is run
//! too and only reported. The numbers are printed (`--nocapture`).
//!
//! Needs `colmap` on PATH, `../shared/data/dtu_scan24` and `build/official` (`make
//! official-models`); skips with a one-line reason when one is missing, except under `CI=true`,
//! where that fails.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use cdsmvs::io::ply::read_ply;
use common::{official_models, shared_file};

/// DTU's depth interval (mm) times the interval scale used for the depth maps.
const INTERVAL_MM: f64 = 2.5 * 1.06;
/// Reference views fused.
const REFS: &str = "0,1,2,9,10,11";
/// Query points per direction of the nearest-neighbour comparison.
const MAX_QUERIES: usize = 20_000;

/// `colmap stereo_fusion` options that mirror our Gipuma fusion with the CLI defaults
/// (`--num-consistent 2 --disp-thresh 0.1`, no normal check):
///
/// * `min_num_pixels 3`: a reference pixel plus at least 2 agreeing pixels of other views.
/// * `max_depth_error 0.0005`: our test is in disparity, `|f b / d_proj - f b / d_j| < 0.1 px`,
///   i.e. a relative depth error of `0.1 * d / (f b)`. Here f is about 1157 px (2892 px scaled to
///   640 wide), d about 650 mm and the baselines between these views 119 to 438 mm, which gives
///   2.2e-4 to 4.7e-4; 5e-4 is the shortest baseline's value, rounded up. (COLMAP's default, 0.01,
///   is 20 to 45 times looser.)
/// * `max_normal_error 180`: our normal check is off by default.
/// * `max_reproj_error 1`: we take the nearest pixel of the projection in each other view, at most
///   0.71 px away; 1 px admits that and little more.
const COLMAP_OPTIONS: [(&str, &str); 4] = [
    ("--StereoFusion.min_num_pixels", "3"),
    ("--StereoFusion.max_depth_error", "0.0005"),
    ("--StereoFusion.max_normal_error", "180"),
    ("--StereoFusion.max_reproj_error", "1"),
];

fn ci() -> bool {
    std::env::var("CI").as_deref() == Ok("true")
}

fn colmap() -> Option<PathBuf> {
    let found = std::env::var_os("PATH")
        .and_then(|p| std::env::split_paths(&p).map(|d| d.join("colmap")).find(|c| c.is_file()));
    if found.is_none() {
        if ci() {
            panic!("colmap is not on PATH (CI=true requires it; apt-get install colmap)");
        }
        eprintln!("skipping: `colmap` is not on PATH (apt-get install colmap to run this test)");
    }
    found
}

fn log_of(o: &std::process::Output) -> String {
    format!("{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// The seconds in the summary line `gipuma fusion: N points from V views in S s`, if present.
fn fusion_seconds(log: &str) -> Option<f64> {
    let line = log.lines().find(|l| l.contains(" fusion: ") && l.contains(" points from "))?;
    let rest = &line[line.rfind(" in ")? + 4..];
    rest.trim().strip_suffix('s')?.trim().parse().ok()
}

/// The sum of COLMAP's per-image times, `Fusing image [i/n] with index k in S s (N points)`.
fn colmap_fusing_seconds(log: &str) -> f64 {
    log.lines()
        .filter(|l| l.starts_with("Fusing image"))
        .filter_map(|l| {
            let rest = &l[l.find(" in ")? + 4..];
            rest[..rest.find('s')?].trim().parse::<f64>().ok()
        })
        .sum()
}

/// Run `colmap stereo_fusion` on `ws`, writing `out`; returns the process's wall time and the sum of
/// COLMAP's per-image fusion times, in seconds.
fn colmap_fusion(colmap: &Path, ws: &Path, out: &Path, options: &[(&str, &str)]) -> (f64, f64) {
    let mut cmd = Command::new(colmap);
    cmd.env("QT_QPA_PLATFORM", "offscreen")
        .args(["stereo_fusion", "--workspace_path"])
        .arg(ws)
        .args(["--workspace_format", "COLMAP", "--input_type", "geometric", "--output_path"])
        .arg(out);
    for (k, v) in options {
        cmd.args([k, v]);
    }
    let t = Instant::now();
    let o = cmd.output().expect("run colmap");
    let secs = t.elapsed().as_secs_f64();
    assert!(o.status.success(), "colmap stereo_fusion failed ({}):\n{}", o.status, log_of(&o));
    assert!(out.is_file(), "colmap wrote no {}:\n{}", out.display(), log_of(&o));
    (secs, colmap_fusing_seconds(&log_of(&o)))
}

/// Points bucketed in a uniform grid of cubic cells, for exact nearest-neighbour queries.
struct Grid<'a> {
    points: &'a [[f32; 3]],
    cell: f64,
    cells: HashMap<[i32; 3], Vec<u32>>,
    /// Smallest and largest cell index on each axis.
    lo: [i32; 3],
    hi: [i32; 3],
}

impl<'a> Grid<'a> {
    fn new(points: &'a [[f32; 3]], cell: f64) -> Self {
        let mut cells: HashMap<[i32; 3], Vec<u32>> = HashMap::new();
        let (mut lo, mut hi) = ([i32::MAX; 3], [i32::MIN; 3]);
        for (i, p) in points.iter().enumerate() {
            let k = Self::key(p, cell);
            for a in 0..3 {
                lo[a] = lo[a].min(k[a]);
                hi[a] = hi[a].max(k[a]);
            }
            cells.entry(k).or_default().push(i as u32);
        }
        Grid { points, cell, cells, lo, hi }
    }

    fn key(p: &[f32; 3], cell: f64) -> [i32; 3] {
        p.map(|c| (c as f64 / cell).floor() as i32)
    }

    /// Distance from `q` to the nearest point. Cells are visited in shells of growing Chebyshev
    /// radius `r` around `q`'s cell; a point outside the shells visited so far is at least
    /// `r * cell` from `q`, so the search stops once the best distance is within that.
    fn nearest(&self, q: &[f32; 3]) -> f64 {
        let c = Self::key(q, self.cell);
        let qd = q.map(|v| v as f64);
        let mut best = f64::INFINITY;
        // Beyond this many shells every cell has been visited (the grid's extent bounds it).
        let max_r = (0..3).map(|a| (self.lo[a] - c[a]).abs().max((self.hi[a] - c[a]).abs())).max().unwrap();
        for r in 0..=max_r {
            for dx in -r..=r {
                for dy in -r..=r {
                    let on_face = dx.abs() == r || dy.abs() == r;
                    let dzs: Vec<i32> = if on_face { (-r..=r).collect() } else { vec![-r, r] };
                    for dz in dzs {
                        let Some(ids) = self.cells.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) else {
                            continue;
                        };
                        for &i in ids {
                            let p = self.points[i as usize];
                            let d2: f64 = (0..3).map(|a| (p[a] as f64 - qd[a]).powi(2)).sum();
                            best = best.min(d2);
                        }
                    }
                }
            }
            if best.sqrt() <= r as f64 * self.cell {
                break;
            }
        }
        best.sqrt()
    }
}

/// Mean distance from (a deterministic subsample of at most [`MAX_QUERIES`] of) `from` to the
/// nearest point of `to`.
fn mean_nn_distance(from: &[[f32; 3]], to: &Grid<'_>) -> f64 {
    let stride = from.len().div_ceil(MAX_QUERIES).max(1);
    let queries: Vec<&[f32; 3]> = from.iter().step_by(stride).collect();
    queries.iter().map(|q| to.nearest(q)).sum::<f64>() / queries.len() as f64
}

#[test]
fn grid_nearest_matches_brute_force() {
    let pts: Vec<[f32; 3]> = (0..500u32)
        .map(|i| {
            let h = |k: u32| ((i.wrapping_mul(2654435761).wrapping_add(k * 40503)) % 1000) as f32 / 10.0;
            [h(1), h(2) * 0.5, h(3) * 2.0]
        })
        .collect();
    let grid = Grid::new(&pts, 3.0);
    for q in [[0.0f32, 0.0, 0.0], [50.0, 20.0, 100.0], [-40.0, 300.0, 7.0], [99.9, 49.9, 199.9]] {
        let brute = pts
            .iter()
            .map(|p| (0..3).map(|a| (p[a] as f64 - q[a] as f64).powi(2)).sum::<f64>().sqrt())
            .fold(f64::INFINITY, f64::min);
        assert!((grid.nearest(&q) - brute).abs() < 1e-9, "query {q:?}");
    }
}

#[test]
fn fusion_agrees_with_colmap_on_dtu_scan24() {
    let Some(colmap) = colmap() else {
        return;
    };
    let Some(scene) = shared_file("data/dtu_scan24") else {
        return;
    };
    let Some(models) = official_models() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let ours_ply = dir.path().join("OURS.ply");
    let ws = dir.path().join("WS");

    // Not `-q`: the summary on stderr carries our fusion's own run time.
    let t = Instant::now();
    let o = Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"))
        .arg(&scene)
        .arg("--models")
        .arg(&models)
        .args(["--size", "640x512", "--interval-scale", "1.06", "--refs", REFS, "--out"])
        .arg(&ours_ply)
        .arg("--colmap-workspace")
        .arg(&ws)
        .output()
        .expect("run cdsmvs-run");
    let engine_secs = t.elapsed().as_secs_f64();
    let log = log_of(&o);
    assert!(o.status.success(), "cdsmvs-run failed ({}):\n{log}", o.status);
    let ours_fusion_secs = fusion_seconds(&log);

    let colmap_ply = dir.path().join("COLMAP.ply");
    let (colmap_secs, colmap_fusing) = colmap_fusion(&colmap, &ws, &colmap_ply, &COLMAP_OPTIONS);
    let default_ply = dir.path().join("COLMAP_default.ply");
    let (default_secs, default_fusing) = colmap_fusion(&colmap, &ws, &default_ply, &[]);

    let ours = read_ply(&ours_ply).unwrap().points;
    let peer = read_ply(&colmap_ply).unwrap().points;
    let peer_default = read_ply(&default_ply).unwrap().points;
    assert!(!ours.is_empty() && !peer.is_empty(), "empty cloud: ours {}, COLMAP {}", ours.len(), peer.len());

    let ours_grid = Grid::new(&ours, INTERVAL_MM);
    let compare = |other: &[[f32; 3]]| {
        let other_grid = Grid::new(other, INTERVAL_MM);
        let ours_to_peer = mean_nn_distance(&ours, &other_grid);
        let peer_to_ours = mean_nn_distance(other, &ours_grid);
        (ours_to_peer, peer_to_ours, 0.5 * (ours_to_peer + peer_to_ours))
    };
    let t = Instant::now();
    let (o2c, c2o, sym) = compare(&peer);
    let (o2d, d2o, sym_d) = compare(&peer_default);
    let nn_secs = t.elapsed().as_secs_f64();

    let secs = |s: Option<f64>| s.map_or("n/a".to_string(), |s| format!("{s:.3} s"));
    eprintln!(
        "cdsmvs-run (6 depth maps, fusion, workspace): {engine_secs:.1} s; our fusion {}",
        secs(ours_fusion_secs)
    );
    eprintln!(
        "ours: {} points; COLMAP (mirrored options {COLMAP_OPTIONS:?}): {} points, fusion {colmap_fusing:.2} s \
         (process {colmap_secs:.2} s)",
        ours.len(),
        peer.len()
    );
    eprintln!(
        "  mean NN distance ours->COLMAP {o2c:.3} mm, COLMAP->ours {c2o:.3} mm, symmetric {sym:.3} mm \
         ({:.3} intervals of {INTERVAL_MM:.2} mm); count ratio {:.3}",
        sym / INTERVAL_MM,
        ours.len() as f64 / peer.len() as f64
    );
    eprintln!(
        "COLMAP default options (reported only): {} points, fusion {default_fusing:.2} s \
         (process {default_secs:.2} s); ours->COLMAP {o2d:.3} mm, \
         COLMAP->ours {d2o:.3} mm, symmetric {sym_d:.3} mm",
        peer_default.len()
    );
    eprintln!("nearest-neighbour comparison: {nn_secs:.2} s");

    let (lo, hi) = (ours.len().min(peer.len()), ours.len().max(peer.len()));
    assert!(
        hi <= 2 * lo,
        "point counts differ by more than a factor of 2: ours {}, COLMAP {}",
        ours.len(),
        peer.len()
    );
    assert!(
        sym < 2.0 * INTERVAL_MM,
        "symmetric mean nearest-neighbour distance {sym:.3} mm is not below 2 intervals ({:.3} mm)",
        2.0 * INTERVAL_MM
    );
}
