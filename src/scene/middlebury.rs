//! Middlebury multi-view scenes: `NAME_par.txt` with one camera a line,
//! `imgname.png k11 k12 k13 k21 k22 k23 k31 k32 k33 r11 r12 r13 r21 r22 r23 r31 r32 r33 t1 t2 t3`
//! (projection `K [R t]`, usually after a first line with the camera count), the images next to it,
//! and a README giving the object's bounding box as two parenthesised triples `(x y z)`.
//!
//! Cameras whose image is not in the folder are skipped (the templeRing subset lists all 47 of the
//! ring). The depth range of a view spans the depths of the corners of the bounding box (enlarged by
//! [`SceneOptions::bbox_margin`] of its size on each side) when the README gives one, else the
//! overlap of the view frustums; sources are ranked from the camera geometry, looking at the box
//! centre when there is a box. The enlarged box is also the scene's [`Scene::volume`]: estimated
//! points outside it (the floor and backdrop around the object) are dropped before fusion.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix4, Vector3};

use super::view_selection::{frustum_depth_ranges, pairs_from_cameras, range_between};
use super::{unique_view_names, Scene, SceneOptions, View};
use crate::error::{Error, Result};
use crate::geometry::camera::{check_camera, Camera};
use crate::io::images::image_size;

/// One camera of a `_par.txt` file.
#[derive(Debug, Clone, PartialEq)]
pub struct ParEntry {
    /// Image file name as the file gives it.
    pub name: String,
    pub camera: Camera,
    /// 1-based line of the entry.
    pub line: usize,
}

/// An axis-aligned box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoundingBox {
    pub min: Vector3<f64>,
    pub max: Vector3<f64>,
}

impl BoundingBox {
    pub fn centre(&self) -> Vector3<f64> {
        0.5 * (self.min + self.max)
    }

    /// The box grown by `frac` of its size on each side.
    pub fn expanded(&self, frac: f64) -> Self {
        let d = (self.max - self.min) * frac;
        Self { min: self.min - d, max: self.max + d }
    }

    pub fn contains(&self, p: &Vector3<f64>) -> bool {
        (0..3).all(|k| p[k] >= self.min[k] && p[k] <= self.max[k])
    }

    pub fn corners(&self) -> [Vector3<f64>; 8] {
        let (a, b) = (self.min, self.max);
        std::array::from_fn(|k| {
            Vector3::new(
                if k & 1 == 0 { a.x } else { b.x },
                if k & 2 == 0 { a.y } else { b.y },
                if k & 4 == 0 { a.z } else { b.z },
            )
        })
    }
}

/// Reads a `_par.txt` file.
pub fn read_par_file(path: &Path) -> Result<Vec<ParEntry>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_par(&text, path)
}

/// Parses the text of a `_par.txt` file; `path` is only used in messages.
pub fn parse_par(text: &str, path: &Path) -> Result<Vec<ParEntry>> {
    // A UTF-8 byte order mark (some Windows editors write one) is not part of the first line.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines =
        text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty()).peekable();
    let mut declared = None;
    if let Some(&(ln, first)) = lines.peek() {
        let toks: Vec<&str> = first.split_whitespace().collect();
        if toks.len() == 1 {
            declared = Some((
                ln,
                toks[0].parse::<usize>().map_err(|_| {
                    Error::parse(path, ln, format!("expected the number of cameras, found `{}`", toks[0]))
                })?,
            ));
            lines.next();
        }
    }
    let mut out: Vec<ParEntry> = Vec::new();
    for (ln, line) in lines {
        let toks: Vec<&str> = line.split_whitespace().collect();
        if toks.len() != 22 {
            return Err(Error::parse(
                path,
                ln,
                format!(
                    "expected `imgname k11 .. k33 r11 .. r33 t1 t2 t3` (22 fields), found {} fields",
                    toks.len()
                ),
            ));
        }
        let mut v = [0.0f64; 21];
        for (k, t) in toks[1..].iter().enumerate() {
            v[k] = t.parse::<f64>().ok().filter(|x| x.is_finite()).ok_or_else(|| {
                Error::parse(path, ln, format!("field {}: expected a number, found `{t}`", k + 2))
            })?;
        }
        let k = Matrix3::from_row_slice(&v[0..9]);
        let r = Matrix3::from_row_slice(&v[9..18]);
        let t = Vector3::new(v[18], v[19], v[20]);
        let ortho = (r.transpose() * r - Matrix3::identity()).abs().max();
        if ortho > 1e-3 || r.determinant() < 0.0 {
            return Err(Error::parse(
                path,
                ln,
                format!(
                    "the rotation of {} is not a rotation (|R^T R - I| = {ortho:.2e}, det {:.3})",
                    toks[0],
                    r.determinant()
                ),
            ));
        }
        if k[(0, 0)] <= 0.0 || k[(1, 1)] <= 0.0 || k[(2, 2)] == 0.0 {
            return Err(Error::parse(
                path,
                ln,
                format!("the intrinsics of {} have no positive focal lengths", toks[0]),
            ));
        }
        let k = k / k[(2, 2)];
        if let Some(prev) = out.iter().find(|e| e.name == toks[0]) {
            return Err(Error::parse(
                path,
                ln,
                format!("{} is listed a second time (first at line {})", toks[0], prev.line),
            ));
        }
        let mut e = Matrix4::identity();
        e.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        e.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
        let mut camera = Camera::new(k, e);
        check_camera(&mut camera)
            .map_err(|msg| Error::parse(path, ln, format!("the camera of {}: {msg}", toks[0])))?;
        out.push(ParEntry { name: toks[0].to_string(), camera, line: ln });
    }
    if let Some((ln, n)) = declared {
        if n != out.len() {
            return Err(Error::parse(
                path,
                ln,
                format!("the file declares {n} cameras but lists {}", out.len()),
            ));
        }
    }
    if out.is_empty() {
        return Err(Error::parse(path, 1, "no camera in the file"));
    }
    Ok(out)
}

/// The bounding box of a Middlebury README: the first two parenthesised triples of numbers (its
/// two corners, in any order). `None` when the text has fewer than two.
pub fn parse_bounding_box(text: &str) -> Option<BoundingBox> {
    let mut triples = Vec::new();
    let mut rest = text;
    while let Some(open) = rest.find('(') {
        let after = &rest[open + 1..];
        let Some(close) = after.find(')') else { break };
        let nums: Vec<f64> = after[..close]
            .split([' ', ',', '\t'])
            .filter(|s| !s.is_empty())
            .map_while(|s| s.parse().ok())
            .collect();
        let fields = after[..close].split([' ', ',', '\t']).filter(|s| !s.is_empty()).count();
        if nums.len() == 3 && fields == 3 && nums.iter().all(|v: &f64| v.is_finite()) {
            triples.push(Vector3::new(nums[0], nums[1], nums[2]));
            if triples.len() == 2 {
                break;
            }
        }
        rest = &after[close + 1..];
    }
    let [a, b] = triples[..] else { return None };
    Some(BoundingBox { min: a.inf(&b), max: a.sup(&b) })
}

/// The README of a Middlebury folder (`README*`, any case), if any.
pub fn find_readme(dir: &Path) -> Option<PathBuf> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.is_file()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.to_ascii_lowercase().starts_with("readme"))
        })
        .collect();
    found.sort();
    found.into_iter().next()
}

/// The bounding box given by the README of `dir`, if there is one.
pub fn read_bounding_box(dir: &Path) -> Result<Option<BoundingBox>> {
    let Some(readme) = find_readme(dir) else {
        return Ok(None);
    };
    let text = std::fs::read(&readme).map_err(|e| Error::io(&readme, e))?;
    let text = String::from_utf8_lossy(&text);
    let b = parse_bounding_box(&text);
    if b.is_none() && text.to_ascii_lowercase().contains("bounding box") {
        tracing::warn!(
            "{}: mentions a bounding box but gives no two `(x y z)` corners; depth ranges come from the view frustums",
            readme.display()
        );
    }
    Ok(b)
}

/// The `*_par.txt` files of `dir`, sorted.
pub fn par_files(dir: &Path) -> Vec<PathBuf> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut v: Vec<PathBuf> = rd
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.is_file() && p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.ends_with("_par.txt"))
        })
        .collect();
    v.sort();
    v
}

/// Opens a Middlebury scene: `path` is the folder (with exactly one `*_par.txt`) or the par file.
pub fn open(path: &Path, opts: &SceneOptions) -> Result<Scene> {
    opts.validate()?;
    let par = if path.is_file() {
        path.to_path_buf()
    } else {
        let found = par_files(path);
        match found.len() {
            0 => {
                return Err(Error::Scene(format!(
                    "{}: no *_par.txt camera file; not a Middlebury scene",
                    path.display()
                )))
            }
            1 => found[0].clone(),
            _ => {
                return Err(Error::Scene(format!(
                    "{}: several camera files ({}); pass the one to use as the scene",
                    path.display(),
                    found
                        .iter()
                        .filter_map(|p| p.file_name())
                        .map(|n| n.to_string_lossy().into_owned())
                        .collect::<Vec<_>>()
                        .join(", ")
                )))
            }
        }
    };
    let dir = par.parent().map(Path::to_path_buf).unwrap_or_default();
    let entries = read_par_file(&par)?;
    let total = entries.len();
    let present: Vec<ParEntry> = entries.into_iter().filter(|e| dir.join(&e.name).is_file()).collect();
    if present.is_empty() {
        return Err(Error::Scene(format!(
            "{}: none of the {total} images it lists is in {}; put the images next to the camera file",
            par.display(),
            dir.display()
        )));
    }
    if present.len() < total {
        tracing::info!(
            "{}: {} of {total} cameras have their image in the folder; using those",
            par.display(),
            present.len()
        );
    }
    let names = unique_view_names(present.iter().map(|e| e.name.as_str()));
    let mut views = Vec::with_capacity(present.len());
    for (index, e) in present.iter().enumerate() {
        let image_path = dir.join(&e.name);
        let (width, height) = image_size(&image_path)?;
        let (cx, cy) = (e.camera.k[(0, 2)], e.camera.k[(1, 2)]);
        if !(0.0..=f64::from(width)).contains(&cx) || !(0.0..=f64::from(height)).contains(&cy) {
            tracing::warn!(
                "{}:{}: principal point ({cx:.1}, {cy:.1}) lies outside the {width}x{height} image; are the intrinsics for another resolution?",
                par.display(),
                e.line
            );
        }
        views.push(View {
            index,
            name: names[index].clone(),
            image_path,
            camera: e.camera.clone(),
            width,
            height,
            depth: None,
            undistortion: None,
            mask: None,
        });
    }

    let bbox = if opts.use_bounding_box { read_bounding_box(&dir)? } else { None };
    let mut need_frustum = Vec::new();
    match bbox {
        Some(b) => {
            let corners = b.expanded(opts.bbox_margin).corners();
            for v in &mut views {
                let zs: Vec<f64> = corners.iter().map(|c| v.camera.project(c).2).collect();
                let near = zs.iter().copied().fold(f64::INFINITY, f64::min);
                let far = zs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                if near > 0.0 && far > near {
                    v.depth = Some(range_between(near, far, opts.numdepth));
                } else {
                    tracing::warn!("view {}: the bounding box is not entirely in front of the camera; depth range from the view frustums", v.name);
                    need_frustum.push(v.index);
                }
            }
        }
        None => {
            tracing::info!(
                "{}: no bounding box; depth ranges from the overlap of the view frustums",
                dir.display()
            );
            need_frustum.extend(0..views.len());
        }
    }
    if !need_frustum.is_empty() {
        let ranges = frustum_depth_ranges(&views, opts.numdepth);
        for &i in &need_frustum {
            views[i].depth = ranges[i];
            if ranges[i].is_none() {
                tracing::warn!(
                    "view {}: no other view sees its frustum; it has no depth range and will be skipped",
                    views[i].name
                );
            }
        }
    }
    let mut pairs = pairs_from_cameras(&views, bbox.map(|b| b.centre()), &opts.selection, opts.max_sources);
    for (v, p) in views.iter().zip(pairs.iter_mut()) {
        if v.depth.is_none() {
            p.clear();
        } else if p.is_empty() {
            tracing::warn!("view {}: no other view sees its centre of interest; it has no source view and will be skipped", v.name);
        }
    }
    let volume = bbox.map(|b| b.expanded(opts.bbox_margin));
    let dir = par.parent().unwrap_or(Path::new("."));
    let inputs = std::iter::once(par.clone()).chain(find_readme(dir)).collect();
    Ok(Scene { root: path.to_path_buf(), views, pairs, volume, inputs })
}
