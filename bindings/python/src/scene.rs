//! `Scene` and `View`: a scene read from a folder, or built from numpy arrays.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use cdsmvs::engine::ImageCache;
use cdsmvs::scene::view_selection::{frustum_depth_ranges, pairs_from_cameras, range_between};
use cdsmvs::scene::{MaskSource, SceneKind, SceneOptions, SelectionParams};
use cdsmvs::{Camera, View};
use nalgebra::{Matrix3, Matrix4};
use ndarray::{Array2, Array3};
use numpy::{PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray3, PyUntypedArrayMethods, ToPyArray};
use pyo3::prelude::*;

use crate::errors::{invalid_data, invalid_option, number, to_py};

/// Where the pixels of a scene's views come from.
pub enum Images {
    /// The views' image files, decoded when a problem needs them; decoded and resized images
    /// are kept between calls up to the cache's budget (neighbouring views share sources).
    Files(Mutex<ImageCache>),
    /// Decoded 8-bit RGB `[H, W, 3]` per view, never on disk.
    Memory(Vec<Arc<Array3<u8>>>),
}

impl Images {
    /// A cache the engine can take the views' images from: the scene's own (files), or a fresh
    /// one holding every in-memory image (an `Arc` each, no copy).
    pub fn with_cache<T>(&self, f: impl FnOnce(&mut ImageCache) -> T) -> T {
        match self {
            Images::Files(cache) => f(&mut cache.lock().unwrap_or_else(|p| p.into_inner())),
            Images::Memory(images) => {
                let mut cache = ImageCache::new(usize::MAX);
                for (i, rgb) in images.iter().enumerate() {
                    cache.insert_decoded(i, rgb.clone());
                }
                f(&mut cache)
            }
        }
    }
}

/// Calibrated views and, per view, its ranked source views.
///
/// Open one from a folder with :meth:`Scene.open` (MVSNet, COLMAP or Middlebury layout, detected),
/// or build one from images and cameras in memory with :meth:`Scene.from_arrays`.
#[pyclass(module = "cdsmvs_engine", name = "Scene", frozen)]
pub struct PyScene {
    pub scene: cdsmvs::Scene,
    pub images: Images,
}

fn parse_kind(kind: &str) -> PyResult<SceneKind> {
    match kind.to_ascii_lowercase().as_str() {
        "mvsnet" => Ok(SceneKind::Mvsnet),
        "colmap" => Ok(SceneKind::Colmap),
        "middlebury" => Ok(SceneKind::Middlebury),
        _ => Err(invalid_option(
            "kind",
            kind,
            "must be \"mvsnet\", \"colmap\" or \"middlebury\" (or None: detect)",
        )),
    }
}

/// A `rows x cols` float64 matrix from any array-like (converted by `numpy.asarray`).
fn matrix(
    py: Python<'_>,
    obj: &Bound<'_, PyAny>,
    rows: usize,
    cols: usize,
    what: &str,
) -> PyResult<Array2<f64>> {
    let arr = py.import("numpy")?.call_method1("asarray", (obj, "float64"))?;
    let arr = arr
        .cast_into::<PyArray2<f64>>()
        .map_err(|_| invalid_data(format!("{what}: expected a {rows}x{cols} matrix of numbers")))?;
    let m = arr.to_owned_array();
    if m.dim() != (rows, cols) {
        return Err(invalid_data(format!("{what}: expected a {rows}x{cols} matrix, got {:?}", m.shape())));
    }
    if m.iter().any(|v| !v.is_finite()) {
        return Err(invalid_data(format!("{what}: has a value that is not a finite number")));
    }
    Ok(m)
}

/// Checks a pinhole intrinsic matrix.
fn intrinsic(m: &Array2<f64>, i: usize) -> PyResult<Matrix3<f64>> {
    let k = Matrix3::from_fn(|r, c| m[[r, c]]);
    if !(k[(0, 0)] > 0.0 && k[(1, 1)] > 0.0) {
        return Err(invalid_data(format!(
            "intrinsics[{i}]: focal lengths K[0,0] = {} and K[1,1] = {} must be positive",
            k[(0, 0)],
            k[(1, 1)]
        )));
    }
    if (k[(1, 0)], k[(2, 0)], k[(2, 1)], k[(2, 2)]) != (0.0, 0.0, 0.0, 1.0) {
        return Err(invalid_data(format!(
            "intrinsics[{i}]: not a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]: {m}"
        )));
    }
    Ok(k)
}

/// Checks a world-to-camera matrix `[[R, t], [0, 0, 0, 1]]` (R a rotation within 1e-4).
fn extrinsic(m: &Array2<f64>, i: usize) -> PyResult<Matrix4<f64>> {
    let e = Matrix4::from_fn(|r, c| m[[r, c]]);
    if (e[(3, 0)], e[(3, 1)], e[(3, 2)], e[(3, 3)]) != (0.0, 0.0, 0.0, 1.0) {
        return Err(invalid_data(format!(
            "extrinsics[{i}]: the last row must be [0, 0, 0, 1] (a world-to-camera [[R, t], [0, 1]]), got {:?}",
            [e[(3, 0)], e[(3, 1)], e[(3, 2)], e[(3, 3)]]
        )));
    }
    let r = e.fixed_view::<3, 3>(0, 0).into_owned();
    let off = (r * r.transpose() - Matrix3::identity()).abs().max();
    if off > 1e-4 || r.determinant() < 0.0 {
        return Err(invalid_data(format!(
            "extrinsics[{i}]: the upper-left 3x3 is not a rotation (|R R^T - I| = {off:.2e}, det {:.4}); \
             give world-to-camera matrices (camera-to-world ones must be inverted)",
            r.determinant()
        )));
    }
    Ok(e)
}

fn view_image(obj: &Bound<'_, PyAny>, i: usize) -> PyResult<Array3<u8>> {
    let arr = obj.cast::<numpy::PyUntypedArray>().map_err(|_| {
        invalid_data(format!("images[{i}]: expected an HxWx3 uint8 numpy array, got {}", type_name(obj)))
    })?;
    let shape = arr.shape().to_vec();
    if shape.len() != 3 || shape[2] != 3 || shape[0] == 0 || shape[1] == 0 {
        return Err(invalid_data(format!(
            "images[{i}]: expected an HxWx3 RGB image, got shape {shape:?} \
             (grey: numpy.repeat(img[..., None], 3, axis=2); RGBA: img[..., :3])"
        )));
    }
    let img: PyReadonlyArray3<'_, u8> = obj.extract().map_err(|_| {
        let dtype = arr.dtype().str().map(|s| s.to_string()).unwrap_or_default();
        invalid_data(format!(
            "images[{i}]: expected an HxWx3 uint8 array, got dtype {dtype} \
             (8-bit RGB: convert floats in [0, 1] with (img * 255).round().astype(numpy.uint8))"
        ))
    })?;
    // The engine resizes from a standard-layout copy (the caller's array may be a strided view).
    Ok(img.as_array().as_standard_layout().into_owned())
}

/// A view name must be a plain file name: the depth maps of the view are written as `NAME.pfm`
/// and so on, so `../x`, `a/b`, absolute paths, `.`/`..`, hidden or empty names would put files
/// outside the folder given, or nowhere sensible.
fn check_name(i: usize, name: &str) -> PyResult<()> {
    let why = if name.is_empty() {
        Some("is empty")
    } else if name.contains(['/', '\\']) {
        Some("contains a path separator")
    } else if name.starts_with('.') {
        Some("starts with '.' (hidden files, '.' and '..')")
    } else if name.contains('\0') || name.chars().any(char::is_control) {
        Some("contains control characters")
    } else if name.len() > 200 {
        Some("is longer than 200 bytes")
    } else {
        None
    };
    match why {
        Some(why) => Err(invalid_data(format!(
            "names[{i}] = {name:?} {why}; view names name output files, so each must be a plain file name \
             (letters, digits, '_', '-', '.' inside)"
        ))),
        None => Ok(()),
    }
}

/// A Python `UserWarning` naming the guessed depth ranges: they come from the overlap of the
/// view frustums, bounded by the cameras' baselines, and can be far from the scene's depths.
fn warn_guessed_ranges(py: Python<'_>, scene: &cdsmvs::Scene) -> PyResult<()> {
    let shown: Vec<String> = scene
        .views
        .iter()
        .take(4)
        .map(|v| match v.depth {
            Some(d) => format!("{} {:.4}..{:.4}", v.name, d.min, d.max.unwrap_or(f64::NAN)),
            None => format!("{} none", v.name),
        })
        .collect();
    let more = if scene.views.len() > 4 { ", .." } else { "" };
    let msg = format!(
        "depth_ranges not given: guessed from the overlap of the view frustums, no farther than where the \
         nearest camera's baseline subtends {} degrees ({}{more}); such guesses can be far from the scene's \
         depths: pass depth_ranges=[(near, far), ..] for exact ones",
        cdsmvs::scene::view_selection::MIN_TRIANGULATION_DEG,
        shown.join(", ")
    );
    let category = py.get_type::<pyo3::exceptions::PyUserWarning>();
    let msg = std::ffi::CString::new(msg).map_err(|e| invalid_data(e.to_string()))?;
    PyErr::warn(py, &category, &msg, 1)
}

/// A mask array: `HxW` of the image's size, any numeric or bool dtype; 0 (`False`) = masked.
fn view_mask(
    py: Python<'_>,
    obj: &Bound<'_, PyAny>,
    i: usize,
    (h, w): (usize, usize),
) -> PyResult<Array2<u8>> {
    let np = py.import("numpy")?;
    let arr = np.call_method1("asarray", (obj,))?;
    let shape: Vec<usize> = arr.getattr("shape")?.extract()?;
    if shape != [h, w] {
        return Err(invalid_data(format!(
            "masks[{i}]: expected an {h}x{w} array (the size of images[{i}]), got shape {shape:?}"
        )));
    }
    let ne = arr.call_method1("__ne__", (0,))?;
    let kept = np.call_method1("asarray", (ne, "uint8"))?;
    let kept = kept.cast_into::<numpy::PyArray2<u8>>().map_err(|_| {
        invalid_data(format!(
            "masks[{i}]: expected a 2-D array of numbers or booleans, got {}",
            type_name(obj)
        ))
    })?;
    Ok(kept.to_owned_array())
}

/// The model files of the COLMAP model in `dir`.
fn model_files(dir: &Path) -> Vec<PathBuf> {
    ["cameras", "images", "points3D", "rigs", "frames"]
        .iter()
        .flat_map(|f| ["bin", "txt"].map(|ext| dir.join(format!("{f}.{ext}"))))
        .filter(|p| p.is_file())
        .collect()
}

/// The folder near `image_dir` holding the model that pycolmap wrote to `written` (the same
/// images with the same poses and cameras, the same points), if any: the project folder (the
/// image folder's parent or grandparent) itself, its `sparse/`, `sparse/N/` and `dense/N/sparse/`.
fn model_folder_of(written: &Path, image_dir: &Path) -> Option<PathBuf> {
    use cdsmvs::scene::colmap::{model_format, ColmapModel};
    let ours = ColmapModel::read(written).ok()?;
    let same = |m: &ColmapModel| {
        m.cameras == ours.cameras
            && m.images.len() == ours.images.len()
            && m.images.iter().zip(&ours.images).all(|((i, a), (j, b))| {
                i == j
                    && a.name == b.name
                    && a.qvec == b.qvec
                    && a.tvec == b.tvec
                    && a.camera_id == b.camera_id
            })
            && m.points.len() == ours.points.len()
            && m.points.iter().zip(&ours.points).all(|((i, a), (j, b))| i == j && a.xyz == b.xyz)
    };
    let image_dir = image_dir.canonicalize().ok()?;
    let mut candidates = Vec::new();
    for project in image_dir.ancestors().skip(1).take(2) {
        candidates.push(project.to_path_buf());
        candidates.push(project.join("sparse"));
        for sub in ["sparse", "dense"] {
            let Ok(entries) = std::fs::read_dir(project.join(sub)) else { continue };
            let mut numbered: Vec<PathBuf> = entries.flatten().map(|e| e.path()).collect();
            numbered.sort();
            for n in numbered {
                candidates.push(if sub == "dense" { n.join("sparse") } else { n });
            }
        }
    }
    candidates.into_iter().find(|c| model_format(c).is_some() && ColmapModel::read(c).is_ok_and(|m| same(&m)))
}

fn type_name(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "an object".into())
}

#[pymethods]
impl PyScene {
    /// Opens the scene at ``path``: an MVSNet folder (``images/``, ``cams/``, ``pair.txt``), a
    /// COLMAP model (with its images) or a Middlebury folder, detected unless ``kind`` names it.
    /// The other keywords are those of the Rust ``SceneOptions`` (COLMAP and Middlebury scenes get
    /// depth ranges and view selection from them); ``masks`` is the folder of per-image masks
    /// (default: ``masks/`` beside ``images/`` when it exists; see docs/masks.md); ``cache_mb``
    /// bounds the images kept between estimates of the scene's views. Distorted COLMAP cameras are
    /// undistorted on load as ``colmap image_undistorter`` does (docs/colmap-input.md).
    #[staticmethod]
    #[pyo3(signature = (path, *, kind=None, numdepth=None, max_sources=None, depth_percentile=None,
                        depth_margin=None, image_dir=None, use_bounding_box=None, bbox_margin=None,
                        masks=None, cache_mb=32))]
    #[allow(clippy::too_many_arguments)]
    fn open(
        py: Python<'_>,
        path: PathBuf,
        kind: Option<&str>,
        #[pyo3(from_py_with = number)] numdepth: Option<u32>,
        #[pyo3(from_py_with = number)] max_sources: Option<usize>,
        #[pyo3(from_py_with = number)] depth_percentile: Option<f64>,
        #[pyo3(from_py_with = number)] depth_margin: Option<f64>,
        image_dir: Option<PathBuf>,
        use_bounding_box: Option<bool>,
        #[pyo3(from_py_with = number)] bbox_margin: Option<f64>,
        masks: Option<PathBuf>,
        #[pyo3(from_py_with = number)] cache_mb: usize,
    ) -> PyResult<Self> {
        let d = SceneOptions::default();
        let options = SceneOptions {
            kind: kind.map(parse_kind).transpose()?,
            numdepth: numdepth.unwrap_or(d.numdepth),
            max_sources: max_sources.unwrap_or(d.max_sources),
            depth_percentile: depth_percentile.unwrap_or(d.depth_percentile),
            depth_margin: depth_margin.unwrap_or(d.depth_margin),
            image_dir,
            use_bounding_box: use_bounding_box.unwrap_or(d.use_bounding_box),
            bbox_margin: bbox_margin.unwrap_or(d.bbox_margin),
            masks,
            ..d
        };
        let scene = py.detach(|| cdsmvs::Scene::open(&path, &options)).map_err(to_py)?;
        let budget =
            cache_mb.checked_mul(1 << 20).ok_or_else(|| invalid_option("cache_mb", cache_mb, "too large"))?;
        Ok(Self { scene, images: Images::Files(Mutex::new(ImageCache::new(budget))) })
    }

    /// The scene of a ``pycolmap.Reconstruction`` (pycolmap from PyPI) whose image names are
    /// relative to ``image_dir``: the same scene as :meth:`Scene.open` on that model written to disk
    /// with those images (registered images in name order, depth ranges and sources from the 3D
    /// points). The other keywords are those of :meth:`Scene.open`.
    #[staticmethod]
    #[pyo3(signature = (reconstruction, image_dir, *, numdepth=None, max_sources=None,
                        depth_percentile=None, depth_margin=None, masks=None, cache_mb=32))]
    #[allow(clippy::too_many_arguments)]
    fn from_pycolmap(
        py: Python<'_>,
        reconstruction: &Bound<'_, PyAny>,
        image_dir: PathBuf,
        #[pyo3(from_py_with = number)] numdepth: Option<u32>,
        #[pyo3(from_py_with = number)] max_sources: Option<usize>,
        #[pyo3(from_py_with = number)] depth_percentile: Option<f64>,
        #[pyo3(from_py_with = number)] depth_margin: Option<f64>,
        masks: Option<PathBuf>,
        #[pyo3(from_py_with = number)] cache_mb: usize,
    ) -> PyResult<Self> {
        if !reconstruction.hasattr("write_binary")? || !reconstruction.hasattr("images")? {
            return Err(invalid_data(format!(
                "from_pycolmap: expected a pycolmap.Reconstruction, got {}",
                type_name(reconstruction)
            )));
        }
        if !image_dir.is_dir() {
            return Err(invalid_data(format!(
                "from_pycolmap: the image folder {} does not exist (the reconstruction's image names are relative to it)",
                image_dir.display()
            )));
        }
        // The model goes through COLMAP's binary files, the format pycolmap and the engine share.
        let tmp = py.import("tempfile")?.call_method1("mkdtemp", ("cdsmvs-pycolmap-",))?;
        let tmp: PathBuf = tmp.extract()?;
        let mut user_model = None;
        let result = (|| -> PyResult<Self> {
            reconstruction.call_method1("write_binary", (tmp.to_string_lossy().into_owned(),))?;
            // The folder the reconstruction was read from, when it lies beside the images: errors
            // name it, and no output may replace it.
            user_model = py.detach(|| model_folder_of(&tmp, &image_dir));
            let mut scene = Self::open(
                py,
                tmp.clone(),
                Some("colmap"),
                numdepth,
                max_sources,
                depth_percentile,
                depth_margin,
                Some(image_dir.clone()),
                None,
                None,
                masks.clone(),
                cache_mb,
            )?;
            scene.scene.root = image_dir.clone();
            scene.scene.inputs = user_model.as_deref().map(model_files).unwrap_or_default();
            Ok(scene)
        })();
        let _ = std::fs::remove_dir_all(&tmp);
        // Errors name the user's model, not the deleted temporary copy.
        result.map_err(|e| {
            let text = e.value(py).str().map(|s| s.to_string()).unwrap_or_default();
            let tmp_text = tmp.display().to_string();
            if !text.contains(&tmp_text) {
                return e;
            }
            let theirs = match &user_model {
                Some(dir) => dir.display().to_string(),
                None => "<the pycolmap.Reconstruction>".to_string(),
            };
            let fixed = text.replace(&tmp_text, &theirs);
            match e.get_type(py).call1((fixed,)) {
                Ok(exc) => PyErr::from_value(exc),
                Err(_) => e,
            }
        })
    }

    /// Builds a scene from images and cameras in memory; nothing is written to disk.
    ///
    /// ``images``: per view an ``HxWx3`` ``uint8`` RGB array (views may differ in size).
    /// ``intrinsics``: per view the 3x3 ``K`` of that image; ``extrinsics``: per view the 4x4
    /// world-to-camera matrix ``[[R, t], [0, 0, 0, 1]]`` (the MVSNet / COLMAP convention).
    /// ``depth_ranges``: per view ``(near, far)`` searched in ``numdepth`` base intervals, or
    /// ``None`` for ranges from the overlap of the view frustums. ``pairs``: per view its source
    /// view indices, best first, or ``None`` to rank them from the camera geometry (at most
    /// ``max_sources``). ``names`` default to the view indices. ``masks``: per view ``None`` or an
    /// ``HxW`` array of the image's size (bool or integers), zero / ``False`` where the view may give
    /// no depth.
    #[staticmethod]
    #[pyo3(signature = (images, intrinsics, extrinsics, depth_ranges=None, *, names=None, pairs=None,
                        numdepth=None, max_sources=None, masks=None))]
    #[allow(clippy::too_many_arguments)]
    fn from_arrays(
        py: Python<'_>,
        images: Vec<Bound<'_, PyAny>>,
        intrinsics: Vec<Bound<'_, PyAny>>,
        extrinsics: Vec<Bound<'_, PyAny>>,
        #[pyo3(from_py_with = number)] depth_ranges: Option<Vec<(f64, f64)>>,
        names: Option<Vec<String>>,
        #[pyo3(from_py_with = number)] pairs: Option<Vec<Vec<usize>>>,
        #[pyo3(from_py_with = number)] numdepth: Option<u32>,
        #[pyo3(from_py_with = number)] max_sources: Option<usize>,
        masks: Option<Vec<Option<Bound<'_, PyAny>>>>,
    ) -> PyResult<Self> {
        let d = SceneOptions::default();
        let numdepth = numdepth.unwrap_or(d.numdepth);
        let max_sources = max_sources.unwrap_or(d.max_sources);
        if numdepth == 0 {
            return Err(invalid_option("numdepth", 0, "needs at least one depth interval (default 192)"));
        }
        if max_sources == 0 {
            return Err(invalid_option(
                "max_sources",
                0,
                "keep at least one source view per view (default 10)",
            ));
        }
        let n = images.len();
        if n < 2 {
            return Err(invalid_data(format!("a scene needs at least 2 views, got {n} images")));
        }
        let count = |what: &str, m: usize| -> PyResult<()> {
            if m == n {
                Ok(())
            } else {
                Err(invalid_data(format!("{n} images but {m} {what}; give one per image")))
            }
        };
        count("intrinsics", intrinsics.len())?;
        count("extrinsics", extrinsics.len())?;
        if let Some(r) = &depth_ranges {
            count("depth ranges", r.len())?;
        }
        if let Some(v) = &names {
            count("names", v.len())?;
        }
        if let Some(p) = &pairs {
            count("source lists (pairs)", p.len())?;
        }
        if let Some(m) = &masks {
            count("masks", m.len())?;
        }
        let mut pixels = Vec::with_capacity(n);
        let mut views = Vec::with_capacity(n);
        for i in 0..n {
            let rgb = view_image(&images[i], i)?;
            let k = intrinsic(&matrix(py, &intrinsics[i], 3, 3, &format!("intrinsics[{i}]"))?, i)?;
            let e = extrinsic(&matrix(py, &extrinsics[i], 4, 4, &format!("extrinsics[{i}]"))?, i)?;
            let depth = match &depth_ranges {
                None => None,
                Some(r) => {
                    let (near, far) = r[i];
                    if !(near.is_finite() && far.is_finite() && near > 0.0 && far > near) {
                        return Err(invalid_data(format!(
                            "depth_ranges[{i}] = ({near}, {far}): needs 0 < near < far (depths along the camera's z axis)"
                        )));
                    }
                    Some(range_between(near, far, numdepth))
                }
            };
            let (h, w, _) = rgb.dim();
            let name = names.as_ref().map_or_else(|| i.to_string(), |v| v[i].clone());
            let too_big =
                |s: usize| u32::try_from(s).map_err(|_| invalid_data(format!("images[{i}] is too large")));
            views.push(View {
                index: i,
                image_path: PathBuf::from(format!("<in memory: view {name}>")),
                name,
                camera: Camera::new(k, e),
                width: too_big(w)?,
                height: too_big(h)?,
                depth,
                undistortion: None,
                mask: match masks.as_ref().and_then(|m| m[i].as_ref()) {
                    None => None,
                    Some(obj) => Some(MaskSource::Pixels(Arc::new(view_mask(py, obj, i, (h, w))?))),
                },
            });
            pixels.push(Arc::new(rgb));
        }
        if let Some(names) = &names {
            for (i, name) in names.iter().enumerate() {
                check_name(i, name)?;
            }
            let mut seen = std::collections::HashSet::new();
            if let Some(dup) = names.iter().find(|n| !seen.insert(n.as_str())) {
                return Err(invalid_data(format!(
                    "names: {dup:?} names two views; view names must be unique"
                )));
            }
        }
        let guessed = depth_ranges.is_none();
        let scene = py.detach(|| -> PyResult<cdsmvs::Scene> {
            if guessed {
                let ranges = frustum_depth_ranges(&views, numdepth);
                for (v, r) in views.iter_mut().zip(ranges) {
                    v.depth = r;
                }
            }
            let pairs = match pairs {
                Some(lists) => {
                    let mut out = Vec::with_capacity(n);
                    for (i, list) in lists.into_iter().enumerate() {
                        let mut seen = Vec::with_capacity(list.len());
                        for j in list {
                            if j >= n || j == i || seen.contains(&j) {
                                let why = if j >= n {
                                    "is not a view index"
                                } else if j == i {
                                    "is the view itself"
                                } else {
                                    "is listed twice"
                                };
                                return Err(invalid_data(format!(
                                    "pairs[{i}]: source {j} {why} (the scene has {n} views)"
                                )));
                            }
                            seen.push(j);
                        }
                        // Sources listed by the caller rank in the given order.
                        let m = seen.len() as f32;
                        out.push(seen.into_iter().enumerate().map(|(r, j)| (j, m - r as f32)).collect());
                    }
                    out
                }
                None => pairs_from_cameras(&views, None, &SelectionParams::default(), max_sources),
            };
            Ok(cdsmvs::Scene {
                root: PathBuf::from("<in memory>"),
                views,
                pairs,
                volume: None,
                inputs: Vec::new(),
            })
        })?;
        scene.check_views().map_err(to_py)?;
        if guessed {
            warn_guessed_ranges(py, &scene)?;
        }
        Ok(Self { scene, images: Images::Memory(pixels) })
    }

    /// The views, in scene order.
    #[getter]
    fn views(&self) -> Vec<PyView> {
        let memory = self.in_memory();
        self.scene.views.iter().map(|v| PyView::new(v, memory)).collect()
    }

    /// View names, in scene order.
    #[getter]
    fn names(&self) -> Vec<String> {
        self.scene.views.iter().map(|v| v.name.clone()).collect()
    }

    /// Per view its sources as ``(view index, score)``, best first.
    #[getter]
    fn pairs(&self) -> Vec<Vec<(usize, f32)>> {
        self.scene.pairs.clone()
    }

    /// The folder the scene was read from (``"<in memory>"`` for :meth:`from_arrays`).
    #[getter]
    fn root(&self) -> PathBuf {
        self.scene.root.clone()
    }

    /// Whether the views' pixels are in memory (:meth:`from_arrays`) rather than in files.
    #[getter]
    fn in_memory(&self) -> bool {
        matches!(self.images, Images::Memory(_))
    }

    /// The box ``((xmin, ymin, zmin), (xmax, ymax, zmax))`` the scene declares it lies in
    /// (Middlebury), or ``None``; fusion drops depths outside it unless told not to.
    #[getter]
    fn volume(&self) -> Option<([f64; 3], [f64; 3])> {
        self.scene.volume.as_ref().map(|b| ([b.min.x, b.min.y, b.min.z], [b.max.x, b.max.y, b.max.z]))
    }

    /// View ``index``'s image as the engine decodes it: ``[H, W, 3]`` uint8 RGB (grey and RGBA
    /// converted, 16-bit scaled to 8 bits; JPEGs decoded by libjpeg-turbo, as OpenCV does;
    /// undistorted when the view's camera distorts).
    fn image<'py>(
        &self,
        py: Python<'py>,
        #[pyo3(from_py_with = number)] index: usize,
    ) -> PyResult<Bound<'py, PyArray3<u8>>> {
        let view = self.scene.views.get(index).ok_or_else(|| {
            invalid_data(format!("view index {index} is not in the scene ({} views)", self.scene.views.len()))
        })?;
        let rgb = match &self.images {
            Images::Memory(images) => images[index].as_ref().clone(),
            Images::Files(_) => py.detach(|| view.load_rgb8()).map_err(to_py)?,
        };
        Ok(PyArray3::from_owned_array(py, rgb))
    }

    /// View ``index``'s mask at the view's size as ``[H, W]`` uint8 (0 = masked, 1 = kept), or
    /// ``None`` when the view has none.
    fn mask<'py>(
        &self,
        py: Python<'py>,
        #[pyo3(from_py_with = number)] index: usize,
    ) -> PyResult<Option<Bound<'py, PyArray2<u8>>>> {
        let view = self.scene.views.get(index).ok_or_else(|| {
            invalid_data(format!("view index {index} is not in the scene ({} views)", self.scene.views.len()))
        })?;
        let mask = py.detach(|| view.load_mask()).map_err(to_py)?;
        Ok(mask.map(|m| PyArray2::from_owned_array(py, m.mapv(|masked| u8::from(!masked)))))
    }

    /// The index of the view named ``name``.
    fn index(&self, name: &str) -> PyResult<usize> {
        self.scene.views.iter().position(|v| v.name == name).ok_or_else(|| {
            invalid_data(format!("no view named {name:?} in the scene ({} views)", self.scene.views.len()))
        })
    }

    fn __len__(&self) -> usize {
        self.scene.views.len()
    }

    fn __repr__(&self) -> String {
        format!(
            "Scene({:?}, {} views{})",
            self.scene.root.display().to_string(),
            self.scene.views.len(),
            if self.in_memory() { ", in memory" } else { "" }
        )
    }
}

/// One calibrated view of a :class:`Scene` (a copy; changing it does not change the scene).
#[pyclass(module = "cdsmvs_engine", name = "View", frozen)]
pub struct PyView {
    /// Position in the scene.
    #[pyo3(get)]
    index: usize,
    #[pyo3(get)]
    name: String,
    /// The image file, or ``None`` for a view built in memory.
    #[pyo3(get)]
    image_path: Option<PathBuf>,
    /// Image width in pixels.
    #[pyo3(get)]
    width: u32,
    /// Image height in pixels.
    #[pyo3(get)]
    height: u32,
    /// ``(depth_min, interval, depth_max, num)`` as read (``depth_max`` and ``num`` may be
    /// ``None``), or ``None`` when the view has no depth range.
    #[pyo3(get)]
    depth_range: Option<(f64, f64, Option<f64>, Option<u32>)>,
    camera: Camera,
}

impl PyView {
    fn new(v: &View, in_memory: bool) -> Self {
        Self {
            index: v.index,
            name: v.name.clone(),
            image_path: (!in_memory).then(|| v.image_path.clone()),
            width: v.width,
            height: v.height,
            depth_range: v.depth.map(|r| (r.min, r.interval, r.max, r.num)),
            camera: v.camera.clone(),
        }
    }
}

/// The camera's 3x3 intrinsics as a float64 array.
pub fn k_array<'py>(py: Python<'py>, camera: &Camera) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((3, 3), |(r, c)| camera.k[(r, c)]).to_pyarray(py)
}

/// The camera's 4x4 world-to-camera matrix as a float64 array.
pub fn extrinsic_array<'py>(py: Python<'py>, camera: &Camera) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((4, 4), |(r, c)| camera.extrinsic[(r, c)]).to_pyarray(py)
}

#[pymethods]
impl PyView {
    /// The 3x3 intrinsic matrix of the image at its stored size (float64).
    #[getter(K)]
    fn intrinsics<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        k_array(py, &self.camera)
    }

    /// The 4x4 world-to-camera matrix (float64).
    #[getter]
    fn world_to_camera<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        extrinsic_array(py, &self.camera)
    }

    fn __repr__(&self) -> String {
        format!("View({}, {:?}, {}x{})", self.index, self.name, self.width, self.height)
    }
}
