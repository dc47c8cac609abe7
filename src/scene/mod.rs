//! Scenes: calibrated views and, per reference view, its ranked source views.

pub mod cam_file;
pub mod mvsnet;
pub mod pair;

use std::path::{Path, PathBuf};

use crate::camera::{Camera, DepthRange};
use crate::error::Result;

/// One calibrated photograph.
#[derive(Debug, Clone)]
pub struct View {
    /// Position of the view in `Scene::views`.
    pub index: usize,
    /// Identifier as the scene names it (MVSNet: the numeric id; COLMAP: the image name).
    pub name: String,
    pub image_path: PathBuf,
    /// Camera for the image at its stored size `width x height`.
    pub camera: Camera,
    pub width: u32,
    pub height: u32,
    /// Depth range searched in this view, when known.
    pub depth: Option<DepthRange>,
}

/// A set of views plus the source views to use for each reference view (best first, with scores).
#[derive(Debug, Clone)]
pub struct Scene {
    pub root: PathBuf,
    pub views: Vec<View>,
    /// `pairs[i]` lists (view index, score) of the sources of view `i`, best first.
    pub pairs: Vec<Vec<(usize, f32)>>,
}

impl Scene {
    /// Opens an MVSNet-layout scene (`images/`, `cams/<stem>_cam.txt`, `pair.txt`); see
    /// [`mvsnet::open`]. Without `pair.txt` the sources are ranked by camera geometry.
    pub fn open_mvsnet(root: impl AsRef<Path>) -> Result<Scene> {
        mvsnet::open(root.as_ref())
    }
}
