//! What kind of scene a path holds.

use std::path::Path;

use super::{colmap, middlebury};
use crate::error::{Error, Result};

/// The scene layouts [`super::Scene::open`] reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SceneKind {
    /// `images/`, `cams/*_cam.txt`, optional `pair.txt` ([`super::mvsnet`]).
    Mvsnet,
    /// A COLMAP sparse model with its images ([`super::colmap`]).
    Colmap,
    /// Middlebury `*_par.txt` with its images ([`super::middlebury`]).
    Middlebury,
}

const COLMAP_FILES: [&str; 6] =
    ["cameras.txt", "images.txt", "points3D.txt", "cameras.bin", "images.bin", "points3D.bin"];

/// Detects the kind of scene at `path`. The MVSNet layout wins when `cams/` and `images/` are both
/// there; then a COLMAP model (in the folder, `sparse/`, `sparse/N/` or `dense/N/sparse/`); then a
/// Middlebury `*_par.txt`. A file is accepted when it is a `*_par.txt` or one of a COLMAP model's
/// files (its folder is the model).
pub fn detect(path: &Path) -> Result<SceneKind> {
    if !path.exists() {
        return Err(Error::Scene(format!("{}: does not exist; give a scene folder", path.display())));
    }
    if path.is_file() {
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        if name.ends_with("_par.txt") {
            return Ok(SceneKind::Middlebury);
        }
        if COLMAP_FILES.contains(&name) {
            return Ok(SceneKind::Colmap);
        }
        return Err(Error::Scene(format!(
            "{}: not a scene; give a folder (MVSNet, COLMAP or Middlebury layout) or a Middlebury *_par.txt",
            path.display()
        )));
    }
    if path.join("cams").is_dir() && path.join("images").is_dir() {
        return Ok(SceneKind::Mvsnet);
    }
    if colmap::locate(path, None).is_some() {
        return Ok(SceneKind::Colmap);
    }
    if !middlebury::par_files(path).is_empty() {
        return Ok(SceneKind::Middlebury);
    }
    let hint = if path.join("images").is_dir() || path.join("cams").is_dir() {
        " (it has only one of images/ and cams/; for plain photos run COLMAP first, e.g. `colmap automatic_reconstructor \
         --workspace_path DIR --image_path DIR/images`, and open DIR)"
    } else {
        ""
    };
    Err(Error::Scene(format!(
        "{}: no scene found{hint}; expected an MVSNet folder (images/, cams/*_cam.txt, pair.txt), a COLMAP model \
         (cameras/images/points3D .bin or .txt, here or in sparse/, sparse/0/, dense/0/sparse/, with the images in \
         images/), or a Middlebury folder (*_par.txt with the images)",
        path.display()
    )))
}
