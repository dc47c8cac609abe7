//! The views the viewer shows: each one's camera, and where its photograph, mask, depth and stage
//! confidences are, from a scene, a `--depth-dir` folder of the one-shot run, or a depth store.

use std::path::{Path, PathBuf};

use ndarray::Array2;

use crate::error::{Error, Result};
use crate::geometry::camera::Camera;
use crate::io::depth_maps::read_pfm;
use crate::scene::{MaskSource, Scene};
use crate::store::{file_stems, DepthStore};

/// Where the depth maps come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DepthSource {
    /// No depth maps: the cloud and the scene's cameras only.
    None,
    /// A one-shot run's `--depth-dir`: `STEM.pfm`, `STEM_conf{1,2,3}.pfm` (needs the scene).
    DepthDir(PathBuf),
    /// A depth store (`--work`): cameras from its records, maps from `depth/`.
    Store(PathBuf),
}

/// One view as the viewer shows it.
#[derive(Debug, Clone)]
pub struct ViewEntry {
    pub name: String,
    /// Camera of the depth map's grid (of the photograph when there is no depth map).
    pub camera: Camera,
    pub width: usize,
    pub height: usize,
    pub image: Option<PathBuf>,
    /// The store's colours at the depth map's size, when the photograph is not at hand.
    pub colors: Option<PathBuf>,
    pub mask: Option<MaskSource>,
    pub depth: Option<PathBuf>,
    /// Stage confidences, coarse to fine.
    pub confidence: Vec<PathBuf>,
}

impl ViewEntry {
    /// The view's depth map, when it has one.
    pub fn load_depth(&self) -> Result<Option<Array2<f32>>> {
        self.depth.as_deref().map(read_pfm).transpose()
    }

    /// The last stage's confidence, when there is one.
    pub fn load_last_confidence(&self) -> Result<Option<Array2<f32>>> {
        self.confidence.last().map(|p| read_pfm(p)).transpose()
    }
}

/// Width and height from a PFM's header, without reading its pixels.
fn pfm_size(path: &Path) -> Result<(usize, usize)> {
    use std::io::Read;
    let mut head = [0u8; 64];
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let n = f.read(&mut head).map_err(|e| Error::io(path, e))?;
    let text = String::from_utf8_lossy(&head[..n]);
    let mut tok = text.split_ascii_whitespace().skip(1);
    let (Some(w), Some(h)) =
        (tok.next().and_then(|t| t.parse().ok()), tok.next().and_then(|t| t.parse().ok()))
    else {
        return Err(Error::Image {
            path: path.to_path_buf(),
            msg: "not a PFM file (no width and height)".into(),
        });
    };
    Ok((w, h))
}

fn scene_entry(scene: &Scene, i: usize) -> ViewEntry {
    let v = &scene.views[i];
    ViewEntry {
        name: v.name.clone(),
        camera: v.camera.clone(),
        width: v.width as usize,
        height: v.height as usize,
        image: Some(v.image_path.clone()),
        colors: None,
        mask: v.mask.clone(),
        depth: None,
        confidence: Vec::new(),
    }
}

/// The views of `scene` and `source` (see [`DepthSource`]).
pub fn view_entries(scene: Option<&Scene>, source: &DepthSource) -> Result<Vec<ViewEntry>> {
    match (source, scene) {
        (DepthSource::None, None) => Ok(Vec::new()),
        (DepthSource::None, Some(s)) => Ok((0..s.views.len()).map(|i| scene_entry(s, i)).collect()),
        (DepthSource::DepthDir(dir), None) => Err(Error::Scene(format!(
            "the depth maps in {} carry no cameras; give the scene they were made from too (--scene SCENE)",
            dir.display()
        ))),
        (DepthSource::DepthDir(dir), Some(s)) => depth_dir_entries(s, dir),
        (DepthSource::Store(root), _) => store_entries(scene, root),
    }
}

fn depth_dir_entries(scene: &Scene, dir: &Path) -> Result<Vec<ViewEntry>> {
    if !dir.is_dir() {
        return Err(Error::Scene(format!("{}: no such folder of depth maps", dir.display())));
    }
    let stems = file_stems(scene);
    let mut out = Vec::with_capacity(stems.len());
    for (i, stem) in stems.iter().enumerate() {
        let mut e = scene_entry(scene, i);
        let depth = dir.join(format!("{stem}.pfm"));
        if depth.is_file() {
            let (w, h) = pfm_size(&depth)?;
            // The engine resizes the photograph to the network size: the camera scales with it.
            e.camera = e.camera.scaled(w as f64 / e.width as f64, h as f64 / e.height as f64);
            (e.width, e.height) = (w, h);
            e.depth = Some(depth);
            e.confidence =
                (1..=3).map(|s| dir.join(format!("{stem}_conf{s}.pfm"))).filter(|p| p.is_file()).collect();
        }
        out.push(e);
    }
    if out.iter().all(|e| e.depth.is_none()) {
        return Err(Error::Scene(format!(
            "{} holds no depth map of the scene's views (looked for {}.pfm and the like)",
            dir.display(),
            stems.first().map_or("STEM", String::as_str)
        )));
    }
    Ok(out)
}

fn store_entries(scene: Option<&Scene>, root: &Path) -> Result<Vec<ViewEntry>> {
    let (store, _) = DepthStore::open(root)?;
    let records = root.join("records");
    let mut stems: Vec<String> = std::fs::read_dir(&records)
        .map_err(|e| Error::io(&records, e))?
        .flatten()
        .filter_map(|e| e.file_name().to_str()?.strip_suffix(".json").map(str::to_owned))
        .filter(|s| !s.starts_with('.'))
        .collect();
    stems.sort();
    let scene_stems = scene.map(file_stems).unwrap_or_default();
    let mut out = Vec::with_capacity(stems.len());
    for stem in &stems {
        let Some(record) = store.read_record(stem)? else { continue };
        let Some(outputs) = record.outputs else { continue };
        let depth_dir = root.join("depth");
        let in_scene = scene_stems.iter().position(|s| s == stem);
        let (image, mask) = match (scene, in_scene) {
            (Some(s), Some(i)) => (Some(s.views[i].image_path.clone()), s.views[i].mask.clone()),
            _ => (None, None),
        };
        out.push(ViewEntry {
            name: record.inputs.reference.view.clone(),
            camera: outputs.camera.camera(),
            width: outputs.width,
            height: outputs.height,
            image,
            colors: Some(depth_dir.join(&outputs.colors.file)),
            mask,
            depth: Some(depth_dir.join(&outputs.depth.file)),
            confidence: outputs.confidence.iter().map(|f| depth_dir.join(&f.file)).collect(),
        });
    }
    if out.is_empty() {
        return Err(Error::Store { path: root.to_path_buf(), msg: "no estimated view in the store".into() });
    }
    Ok(out)
}
