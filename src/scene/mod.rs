//! Scenes: calibrated views and, per reference view, its ranked source views.

pub mod cam_file;
pub mod colmap;
pub mod detect;
pub mod mask;
pub mod middlebury;
pub mod mvsnet;
pub mod pair;
pub mod view_selection;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub use colmap::undistort::Undistortion;
pub use detect::{detect, SceneKind};
pub use mask::MaskSource;
pub use middlebury::BoundingBox;
pub use view_selection::SelectionParams;

use crate::error::{Error, Result};
use crate::geometry::camera::{Camera, DepthRange};

/// One calibrated photograph.
#[derive(Debug, Clone)]
pub struct View {
    /// Position of the view in `Scene::views`.
    pub index: usize,
    /// Identifier as the scene names it (MVSNet: the numeric id; COLMAP and Middlebury: the image
    /// name without its extension, `/` replaced by `_`; see [`unique_view_names`]).
    pub name: String,
    pub image_path: PathBuf,
    /// Camera for the image at its stored size `width x height`.
    pub camera: Camera,
    pub width: u32,
    pub height: u32,
    /// Depth range searched in this view, when known.
    pub depth: Option<DepthRange>,
    /// How the image file is resampled to `camera` when it is loaded (a distorted COLMAP camera,
    /// see [`colmap::undistort`]); `None`: the file is the view as it is.
    pub undistortion: Option<Arc<Undistortion>>,
    /// Where the view may give no depth ([`mask`]); `None`: nowhere masked.
    pub mask: Option<MaskSource>,
}

impl View {
    /// The size of the image file (before undistortion).
    pub fn source_size(&self) -> (u32, u32) {
        match &self.undistortion {
            Some(u) => (u.source.width, u.source.height),
            None => (self.width, self.height),
        }
    }

    /// The view's photograph as 8-bit RGB `[height, width, 3]`: the image file, undistorted when
    /// the view's camera distorts.
    pub fn load_rgb8(&self) -> Result<ndarray::Array3<u8>> {
        let rgb = crate::io::images::load_rgb8(&self.image_path)?;
        let Some(u) = &self.undistortion else { return Ok(rgb) };
        let (h, w, _) = rgb.dim();
        if (w as u32, h as u32) != (u.source.width, u.source.height) {
            return Err(Error::Image {
                path: self.image_path.clone(),
                msg: format!(
                    "is {w}x{h}, but the scene was opened with it at {}x{}; the file changed: open the scene again",
                    u.source.width, u.source.height
                ),
            });
        }
        Ok(u.image(&rgb))
    }
}

/// A set of views plus the source views to use for each reference view (best first, with scores).
#[derive(Debug, Clone)]
pub struct Scene {
    pub root: PathBuf,
    pub views: Vec<View>,
    /// `pairs[i]` lists (view index, score) of the sources of view `i`, best first.
    pub pairs: Vec<Vec<(usize, f32)>>,
    /// The region the scene is known to lie in, when it declares one (Middlebury: the README's
    /// bounding box grown by [`SceneOptions::bbox_margin`], the box its depth ranges come from).
    /// Depths whose point falls outside it are dropped before fusion ([`crate::pipeline::DepthMask`]).
    pub volume: Option<BoundingBox>,
    /// The files the scene was read from besides its images (cam files and `pair.txt`, the COLMAP
    /// model, Middlebury's parameters and README); see [`Scene::input_files`].
    pub inputs: Vec<PathBuf>,
}

/// How [`Scene::open`] reads scenes that do not carry depth ranges and view selection (COLMAP,
/// Middlebury). MVSNet folders are read as they are.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneOptions {
    /// Read the path as this kind instead of detecting it.
    pub kind: Option<SceneKind>,
    /// Base depth hypotheses: computed ranges are split into this many intervals (`--numdepth`).
    pub numdepth: u32,
    /// Sources kept per view, best first (the engine uses the first `views - 1`).
    pub max_sources: usize,
    /// View selection score.
    pub selection: SelectionParams,
    /// COLMAP: percentile (in percent) of a view's sparse point depths taken as its near end (and
    /// `100 - p` as its far end).
    pub depth_percentile: f64,
    /// COLMAP: the range is widened to `near * (1 - m) .. far * (1 + m)`.
    pub depth_margin: f64,
    /// COLMAP: the folder the model's image names are relative to (default: found next to the model).
    pub image_dir: Option<PathBuf>,
    /// The folder of the views' masks (`--masks`); `None`: `masks/` beside the images when it
    /// exists (see [`mask`]).
    pub masks: Option<PathBuf>,
    /// Middlebury: use the README's bounding box for the depth ranges (else the frustum overlap).
    pub use_bounding_box: bool,
    /// Middlebury: the box is enlarged by this fraction of its size on each side first. The READMEs'
    /// boxes are tight: the objects' fused points reach about 1 % past them, the floor and backdrop
    /// around the objects lie far beyond, so 2 % keeps the object and leaves the rest out.
    pub bbox_margin: f64,
}

impl Default for SceneOptions {
    fn default() -> Self {
        Self {
            kind: None,
            numdepth: crate::engine::cascade::DEFAULT_NUM_DEPTH,
            max_sources: mvsnet::GEOMETRIC_SOURCES,
            selection: SelectionParams::default(),
            depth_percentile: 1.0,
            depth_margin: 0.25,
            image_dir: None,
            masks: None,
            use_bounding_box: true,
            bbox_margin: 0.02,
        }
    }
}

impl SceneOptions {
    /// Checks the values; the error names the option and what is accepted.
    pub fn validate(&self) -> Result<()> {
        let bad = |name: &'static str, value: String, msg: &str| {
            Err(Error::InvalidOption { name, value, msg: msg.into() })
        };
        if self.numdepth == 0 {
            return bad("numdepth", "0".into(), "needs at least one depth interval (default 192)");
        }
        if self.max_sources == 0 {
            return bad("max_sources", "0".into(), "keep at least one source view per view (default 10)");
        }
        if !(0.0..50.0).contains(&self.depth_percentile) {
            return bad(
                "depth_percentile",
                self.depth_percentile.to_string(),
                "must be in [0, 50) percent (default 1)",
            );
        }
        if !(0.0..1.0).contains(&self.depth_margin) {
            return bad("depth_margin", self.depth_margin.to_string(), "must be in [0, 1) (default 0.25)");
        }
        if !(self.bbox_margin.is_finite() && self.bbox_margin > -0.5) {
            return bad(
                "bbox_margin",
                self.bbox_margin.to_string(),
                "must be a number above -0.5 (default 0.02)",
            );
        }
        let s = &self.selection;
        if !(s.theta0_deg.is_finite() && s.sigma1_deg > 0.0 && s.sigma2_deg > 0.0) {
            return bad(
                "selection",
                format!("{s:?}"),
                "theta0 must be finite and both sigmas positive (MVSNet: 5, 1, 10 degrees)",
            );
        }
        Ok(())
    }
}

/// View names from image file names: the name without its extension, with `/` and `\\` replaced by
/// `_`. Names that would collide keep their extension, and a `_N` suffix if they still collide.
pub fn unique_view_names<'a>(image_names: impl IntoIterator<Item = &'a str>) -> Vec<String> {
    let flat = |s: &str| s.chars().map(|c| if c == '/' || c == '\\' { '_' } else { c }).collect::<String>();
    let full: Vec<String> = image_names.into_iter().map(flat).collect();
    let stem = |s: &str| match s.rfind('.') {
        Some(i) if i > 0 && !s[i..].contains('_') => s[..i].to_string(),
        _ => s.to_string(),
    };
    let mut count: HashMap<String, usize> = HashMap::new();
    for f in &full {
        *count.entry(stem(f)).or_default() += 1;
    }
    let mut names: Vec<String> =
        full.iter().map(|f| if count[&stem(f)] == 1 { stem(f) } else { f.clone() }).collect();
    // A name taken twice gets the first `_N` suffix no other name has (`a_2` may be a name itself).
    // Names are compared ignoring letter case: `A` and `a` name one file on a case-insensitive
    // file system (macOS, Windows), where the outputs named after them would replace each other.
    let fold = |s: &str| s.to_lowercase();
    let mut taken: std::collections::HashSet<String> = std::collections::HashSet::new();
    let mut first: std::collections::HashSet<String> = std::collections::HashSet::new();
    let originals: std::collections::HashSet<String> = names.iter().map(|n| fold(n)).collect();
    for n in &mut names {
        if first.insert(fold(n)) {
            taken.insert(fold(n));
            continue;
        }
        let mut k = 2;
        while taken.contains(&fold(&format!("{n}_{k}"))) || originals.contains(&fold(&format!("{n}_{k}"))) {
            k += 1;
        }
        *n = format!("{n}_{k}");
        taken.insert(fold(n));
    }
    names
}

impl Scene {
    /// Opens the scene at `path`, detecting its kind ([`detect()`]) unless `options.kind` names it:
    /// an MVSNet folder ([`mvsnet::open`], `pair.txt` kept), a COLMAP model ([`colmap::open`]) or a
    /// Middlebury folder ([`middlebury::open`]).
    pub fn open(path: impl AsRef<Path>, options: &SceneOptions) -> Result<Scene> {
        let path = path.as_ref();
        options.validate()?;
        let kind = match options.kind {
            Some(k) => k,
            None => detect(path)?,
        };
        tracing::info!(scene = %path.display(), ?kind, "opening scene");
        let dir = if path.is_file() { path.parent().unwrap_or(Path::new(".")) } else { path };
        let (mut scene, image_dir) = match kind {
            SceneKind::Mvsnet => (mvsnet::open(path)?, path.join("images")),
            SceneKind::Colmap => {
                let scene = colmap::open(dir, options)?;
                let image_dir = colmap::locate(dir, options.image_dir.as_deref())
                    .map(|l| l.image_dir)
                    .unwrap_or_else(|| dir.join("images"));
                (scene, image_dir)
            }
            SceneKind::Middlebury => (middlebury::open(path, options)?, dir.to_path_buf()),
        };
        mask::attach_masks(&mut scene, &image_dir, options.masks.as_deref())?;
        scene.check_views()?;
        Ok(scene)
    }

    /// Checks every view before any work (done by [`Scene::open`]; a scene built otherwise should
    /// call it): a camera that is a lens for its image
    /// ([`crate::geometry::camera::check_camera_for_image`]: no empty image, no focal length of
    /// 1e300, finite entries), a depth range of finite positive numbers, and view names that are
    /// unique (outputs are named after them).
    pub fn check_views(&self) -> Result<()> {
        let mut names: HashMap<&str, usize> = HashMap::new();
        for (i, v) in self.views.iter().enumerate() {
            let bad = |msg: String| {
                Error::Scene(format!("view {i} {:?} ({}): {msg}", v.name, v.image_path.display()))
            };
            crate::geometry::camera::check_camera_for_image(&v.camera, v.width, v.height).map_err(bad)?;
            if let Some(d) = v.depth {
                let max_ok = d.max.is_none_or(|m| m.is_finite() && m > d.min);
                if !(d.min.is_finite()
                    && d.min >= 0.0
                    && d.interval.is_finite()
                    && d.interval > 0.0
                    && max_ok)
                {
                    return Err(bad(format!(
                        "the depth range (min {}, interval {}, max {:?}) is not finite, positive numbers with max > min",
                        d.min, d.interval, d.max
                    )));
                }
            }
            if let Some(first) = names.insert(v.name.as_str(), i) {
                return Err(bad(format!(
                    "view {first} has the same name; view names must be unique (outputs are named after them)"
                )));
            }
        }
        Ok(())
    }

    /// Every file the scene was read from: the images, their mask files, then [`Scene::inputs`].
    /// Outputs are checked against this list before any work
    /// ([`crate::io::outputs::check_not_input`]).
    pub fn input_files(&self) -> Vec<PathBuf> {
        let mut files: Vec<PathBuf> = self.views.iter().map(|v| v.image_path.clone()).collect();
        files.extend(self.views.iter().filter_map(|v| match &v.mask {
            Some(mask::MaskSource::File(p)) => Some(p.clone()),
            _ => None,
        }));
        files.extend(self.inputs.iter().cloned());
        files.dedup();
        files
    }

    /// The folders of the scene's image and mask files, each once: no output folder may be one of
    /// them ([`crate::io::outputs::check_outputs`]), as the next run would read its files as images
    /// or masks.
    pub fn input_folders(&self) -> Vec<PathBuf> {
        let mut folders: Vec<PathBuf> = Vec::new();
        let files = self.views.iter().flat_map(|v| {
            let mask = match &v.mask {
                Some(mask::MaskSource::File(p)) => Some(p.as_path()),
                _ => None,
            };
            std::iter::once(v.image_path.as_path()).chain(mask)
        });
        // In-memory views name no file.
        for f in files.filter(|f| f.is_file()) {
            if let Some(d) = f.parent() {
                let d = if d.as_os_str().is_empty() { Path::new(".") } else { d };
                if !folders.iter().any(|x| x == d) {
                    folders.push(d.to_path_buf());
                }
            }
        }
        folders
    }

    /// Opens an MVSNet-layout scene (`images/`, `cams/<stem>_cam.txt`, `pair.txt`); see
    /// [`mvsnet::open`]. Without `pair.txt` the sources are ranked by camera geometry.
    pub fn open_mvsnet(root: impl AsRef<Path>) -> Result<Scene> {
        mvsnet::open(root.as_ref())
    }
}
