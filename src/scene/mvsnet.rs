//! MVSNet scene layout: `images/<stem>.{jpg,jpeg,png,tif,tiff}`, `cams/<stem>_cam.txt`, `pair.txt`.
//!
//! Stems are usually `%08d`; any stem works as long as image and cam file share it (numeric stems
//! also match across zero padding, e.g. `1.jpg` with `00000001_cam.txt`). When `pair.txt` is missing
//! the sources are ranked from the camera geometry instead.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};

use super::cam_file::read_cam_file;
use super::pair::read_pair_file;
use super::{Scene, View};
use crate::error::{Error, Result};
use crate::io::images::image_size;

/// Sources kept per view when ranking by geometry (as many as a DTU `pair.txt` lists).
pub const GEOMETRIC_SOURCES: usize = 10;

const IMAGE_EXTS: [&str; 5] = ["jpg", "jpeg", "png", "tif", "tiff"];

fn list_dir(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut out = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let p = entry.path();
        if p.is_file() {
            out.push(p);
        }
    }
    out.sort();
    Ok(out)
}

fn file_name(p: &Path) -> String {
    p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
}

/// Opens an MVSNet scene folder. Every camera file needs an image and every image a camera file;
/// views are ordered by numeric id (or by stem when the stems are not numbers).
pub fn open(root: &Path) -> Result<Scene> {
    if !root.is_dir() {
        return Err(Error::Scene(format!(
            "{}: not a folder; expected an MVSNet scene with images/, cams/ and pair.txt",
            root.display()
        )));
    }
    let cams_dir = root.join("cams");
    let images_dir = root.join("images");
    for d in [&cams_dir, &images_dir] {
        if !d.is_dir() {
            return Err(Error::Scene(format!(
                "{}: missing; an MVSNet scene needs images/ and cams/ (with <stem>_cam.txt per image)",
                d.display()
            )));
        }
    }

    let mut cams: Vec<(String, PathBuf)> = list_dir(&cams_dir)?
        .into_iter()
        .filter_map(|p| file_name(&p).strip_suffix("_cam.txt").map(|s| (s.to_string(), p.clone())))
        .collect();
    if cams.is_empty() {
        return Err(Error::Scene(format!("{}: no camera files (<stem>_cam.txt)", cams_dir.display())));
    }
    let ids: Option<Vec<u32>> = cams.iter().map(|(s, _)| s.parse::<u32>().ok()).collect();
    let numeric = ids.is_some();
    if numeric {
        cams.sort_by_key(|(s, _)| s.parse::<u32>().unwrap_or(u32::MAX));
        for w in cams.windows(2) {
            if w[0].0.parse::<u32>().ok() == w[1].0.parse::<u32>().ok() {
                return Err(Error::Scene(format!(
                    "{} and {} both name view {}; keep one",
                    w[0].1.display(),
                    w[1].1.display(),
                    w[0].0.parse::<u32>().unwrap_or(0)
                )));
            }
        }
    }

    // Images by stem (and by numeric value of the stem).
    let mut by_stem: HashMap<String, Vec<PathBuf>> = HashMap::new();
    for p in list_dir(&images_dir)? {
        let ext = p.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
        if !IMAGE_EXTS.contains(&ext.as_str()) {
            continue;
        }
        let stem = p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        by_stem.entry(stem).or_default().push(p);
    }
    let mut by_id: HashMap<u32, Vec<String>> = HashMap::new();
    for stem in by_stem.keys() {
        if let Ok(id) = stem.parse::<u32>() {
            by_id.entry(id).or_default().push(stem.clone());
        }
    }

    let mut used: HashSet<String> = HashSet::new();
    let mut views = Vec::with_capacity(cams.len());
    for (index, (stem, cam_path)) in cams.iter().enumerate() {
        let id = stem.parse::<u32>().ok().filter(|_| numeric);
        let img_stem = if by_stem.contains_key(stem) {
            Some(stem.clone())
        } else {
            id.and_then(|id| by_id.get(&id)).and_then(|v| (v.len() == 1).then(|| v[0].clone()))
        };
        let Some(img_stem) = img_stem else {
            return Err(Error::Scene(format!(
                "{}: no image for this camera; expected {}/{stem}.jpg (or .jpeg/.png/.tif/.tiff)",
                cam_path.display(),
                images_dir.display()
            )));
        };
        let paths = &by_stem[&img_stem];
        if paths.len() > 1 {
            return Err(Error::Scene(format!(
                "{} and {} are both images of view {stem}; keep one",
                paths[0].display(),
                paths[1].display()
            )));
        }
        used.insert(img_stem.clone());
        let image_path = paths[0].clone();
        let (camera, depth) = read_cam_file(cam_path)?;
        let (width, height) = image_size(&image_path)?;
        let (cx, cy) = (camera.k[(0, 2)], camera.k[(1, 2)]);
        if !(0.0..=f64::from(width)).contains(&cx) || !(0.0..=f64::from(height)).contains(&cy) {
            tracing::warn!(
                "{}: principal point ({cx:.1}, {cy:.1}) lies outside the {width}x{height} image {}; are the intrinsics for another resolution?",
                cam_path.display(),
                image_path.display()
            );
        }
        views.push(View {
            index,
            name: id.map_or_else(|| stem.clone(), |i| i.to_string()),
            image_path,
            camera,
            width,
            height,
            depth,
            undistortion: None,
            mask: None,
        });
    }
    let mut orphans: Vec<&PathBuf> =
        by_stem.iter().filter(|(s, _)| !used.contains(*s)).flat_map(|(_, p)| p.iter()).collect();
    orphans.sort();
    if let Some(first) = orphans.first() {
        return Err(Error::Scene(format!(
            "{}: no camera file {}/{}_cam.txt for this image ({} image(s) without one); add the cam files or move the images out of images/",
            first.display(),
            cams_dir.display(),
            first.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default(),
            orphans.len()
        )));
    }

    let pair_path = root.join("pair.txt");
    let pairs = if pair_path.is_file() {
        let list = read_pair_file(&pair_path)?;
        // Numeric scenes: pair ids are the view ids; otherwise positions in stem order.
        let index_of: HashMap<u32, usize> = if numeric {
            cams.iter()
                .enumerate()
                .filter_map(|(i, (s, _))| s.parse::<u32>().ok().map(|id| (id, i)))
                .collect()
        } else {
            (0..views.len()).map(|i| (i as u32, i)).collect()
        };
        list.resolve(&pair_path, &index_of, views.len())
    } else {
        tracing::info!(
            "{}: no pair.txt; ranking source views by camera geometry (triangulation angle at each view's centre of interest)",
            root.display()
        );
        geometric_pairs(&views, GEOMETRIC_SOURCES)
    };

    let mut inputs: Vec<PathBuf> = cams.iter().map(|(_, p)| p.clone()).collect();
    if pair_path.is_file() {
        inputs.push(pair_path);
    }
    Ok(Scene { root: root.to_path_buf(), views, pairs, volume: None, inputs })
}

/// Ranks the sources of every view from the cameras alone, best first, at most `max_sources`.
///
/// Each view looks at a point `X` on its optical axis (at the middle of its depth range, or where
/// the optical axes of all views come closest). A source scores by the triangulation angle at `X`,
/// peaked at 5 degrees (Gaussian with sigma 1 degree below, 10 above, as MVSNet's view selection),
/// times the agreement of the optical axes; sources that do not see `X` are scored down.
pub fn geometric_pairs(views: &[View], max_sources: usize) -> Vec<Vec<(usize, f32)>> {
    let centres: Vec<Vector3<f64>> = views.iter().map(|v| v.camera.center()).collect();
    let axes: Vec<Vector3<f64>> =
        views.iter().map(|v| v.camera.rotation().row(2).transpose().normalize()).collect();

    // Least-squares point nearest to all optical axes.
    let mut a = Matrix3::zeros();
    let mut b = Vector3::zeros();
    for (c, d) in centres.iter().zip(&axes) {
        let p = Matrix3::identity() - d * d.transpose();
        a += p;
        b += p * c;
    }
    let focus = a.try_inverse().map(|inv| inv * b).filter(|p| p.iter().all(|v| v.is_finite()));

    views
        .iter()
        .enumerate()
        .map(|(i, vi)| {
            let ci = centres[i];
            let depth = vi
                .depth
                .map(|r| {
                    let max = r
                        .max
                        .unwrap_or(r.min + f64::from(crate::engine::cascade::DEFAULT_NUM_DEPTH) * r.interval);
                    0.5 * (r.min + max)
                })
                .or_else(|| focus.map(|f| (f - ci).dot(&axes[i])).filter(|&d| d > 0.0))
                .unwrap_or_else(|| {
                    let n = (centres.len() - 1).max(1) as f64;
                    centres.iter().map(|c| (c - ci).norm()).sum::<f64>() / n
                });
            let x = ci + axes[i] * depth;
            let mut scored: Vec<(usize, f32)> = views
                .iter()
                .enumerate()
                .filter(|&(j, _)| j != i)
                .filter_map(|(j, vj)| {
                    let (ri, rj) = (ci - x, centres[j] - x);
                    let (ni, nj) = (ri.norm(), rj.norm());
                    if ni == 0.0 || nj == 0.0 {
                        return None;
                    }
                    let theta = (ri.dot(&rj) / (ni * nj)).clamp(-1.0, 1.0).acos().to_degrees();
                    let sigma = if theta <= 5.0 { 1.0 } else { 10.0 };
                    let mut s = (-(theta - 5.0).powi(2) / (2.0 * sigma * sigma)).exp();
                    s *= 0.5 * (1.0 + axes[i].dot(&axes[j]));
                    let (u, v, z) = vj.camera.project(&x);
                    let inside = z > 0.0
                        && u >= 0.0
                        && v >= 0.0
                        && u < f64::from(vj.width)
                        && v < f64::from(vj.height);
                    if !inside {
                        s *= 0.05;
                    }
                    (s.is_finite() && s > 0.0).then_some((j, s as f32))
                })
                .collect();
            scored.sort_by(|p, q| q.1.total_cmp(&p.1));
            scored.truncate(max_sources);
            scored
        })
        .collect()
}
