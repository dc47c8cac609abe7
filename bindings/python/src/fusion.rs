//! `fuse`, `Cloud` and PLY writing.

use std::path::PathBuf;

use cdsmvs::fusion::{
    fuse_with_tracks, ConsistencyOptions, FusedCloud, FusionMethod, FusionView, GipumaOptions, Tracks,
};
use cdsmvs::io::colmap_sparse::{image_names, write_sparse_model, SparseImage, SparseModelOptions};
use cdsmvs::io::outputs::{check_outputs, Inputs, Output};
use cdsmvs::io::ply::{self, PlyFormat};
use cdsmvs::pipeline::{mask_depth, DepthMask};
use cdsmvs::Camera;
use ndarray::{Array1, Array2};
use numpy::{PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::engine::PyEstimate;
use crate::errors::{invalid_data, invalid_option, number, to_py};
use crate::scene::PyScene;

/// A fused point cloud: one row per point of ``points`` (float32 ``[N, 3]``, world frame),
/// ``normals`` (unit, float32 ``[N, 3]``; zero where none could be estimated), ``colors``
/// (uint8 ``[N, 3]`` RGB) and ``origins`` (uint32 ``[N, 4]``: the position of the reference
/// estimate in the list given to :func:`fuse`, pixel x, pixel y, the number of other views that
/// agreed). ``track_offsets`` (uint64 ``[N + 1]``) and ``track_elements`` (uint32 ``[M, 3]``:
/// estimate position, pixel x, pixel y) say which views and pixels confirmed each point: point
/// ``i`` owns rows ``track_offsets[i]:track_offsets[i + 1]``, its reference pixel first.
#[pyclass(module = "cdsmvs_engine", name = "Cloud", frozen)]
pub struct PyCloud {
    #[pyo3(get)]
    points: Py<PyArray2<f32>>,
    #[pyo3(get)]
    normals: Py<PyArray2<f32>>,
    #[pyo3(get)]
    colors: Py<PyArray2<u8>>,
    #[pyo3(get)]
    origins: Py<PyArray2<u32>>,
    /// Per fused view, the fraction of its valid pixels kept as points.
    #[pyo3(get)]
    kept_fraction: Py<PyArray1<f32>>,
    /// What fusion did, per view (the text ``cdsmvs-run`` prints).
    #[pyo3(get)]
    summary: String,
    /// The files and image folders of the scene it was fused from, which the writers must not
    /// overwrite or write into.
    inputs: Inputs,
    #[pyo3(get)]
    track_offsets: Py<PyArray1<u64>>,
    #[pyo3(get)]
    track_elements: Py<PyArray2<u32>>,
    /// The cloud as fused, for the sparse model (tracks and colours read from here).
    fused: FusedCloud,
    /// Per fused estimate: its scene view and the depth map's camera.
    sources: Vec<(usize, Camera)>,
}

/// `n x 3` rows as an `[n, 3]` array, the Vec's buffer reused.
fn rows<T: Clone>(v: Vec<[T; 3]>) -> Array2<T> {
    let n = v.len();
    Array2::from_shape_vec((n, 3), v.into_flattened()).expect("3 values per row")
}

impl PyCloud {
    fn new(py: Python<'_>, mut cloud: FusedCloud, sources: Vec<(usize, Camera)>, inputs: Inputs) -> Self {
        let summary = cloud.summary.to_string();
        let tracks = cloud.tracks.clone().unwrap_or_default();
        let offsets = Array1::from(tracks.offsets.iter().map(|&o| o as u64).collect::<Vec<_>>());
        let elements: Vec<[u32; 3]> = tracks.elements.iter().map(|e| [e.view, e.x, e.y]).collect();
        // The arrays below take the cloud's vectors; the kept copy holds what the model needs.
        let fused = FusedCloud {
            points: cloud.points.clone(),
            normals: cloud.normals.clone(),
            colors: cloud.colors.clone(),
            origins: Vec::new(),
            tracks: cloud.tracks.take().or_else(|| Some(Tracks::default())),
            per_view_kept: Vec::new(),
            summary: cloud.summary.clone(),
        };
        let origins: Vec<[u32; 4]> =
            cloud.origins.iter().map(|o| [o.view, o.x, o.y, o.num_consistent]).collect();
        let n = origins.len();
        let origins = Array2::from_shape_vec((n, 4), origins.into_flattened()).expect("4 values per row");
        Self {
            points: PyArray2::from_owned_array(py, rows(cloud.points)).unbind(),
            normals: PyArray2::from_owned_array(py, rows(cloud.normals)).unbind(),
            colors: PyArray2::from_owned_array(py, rows(cloud.colors)).unbind(),
            origins: PyArray2::from_owned_array(py, origins).unbind(),
            kept_fraction: PyArray1::from_owned_array(py, Array1::from(cloud.per_view_kept)).unbind(),
            summary,
            inputs,
            track_offsets: PyArray1::from_owned_array(py, offsets).unbind(),
            track_elements: PyArray2::from_owned_array(py, rows(elements)).unbind(),
            fused,
            sources,
        }
    }
}

/// `[N, 3]` rows of an array, copied.
fn read_rows<T: numpy::Element + Copy>(a: &Bound<'_, PyArray2<T>>, what: &str) -> PyResult<Vec<[T; 3]>> {
    let r: PyReadonlyArray2<'_, T> = a.readonly();
    let v = r.as_array();
    if v.ncols() != 3 {
        return Err(invalid_data(format!("{what}: expected [N, 3], got {:?}", a.shape())));
    }
    Ok(v.rows().into_iter().map(|row| [row[0], row[1], row[2]]).collect())
}

/// `[N, 3]` float32 rows of any array-like (converted by `numpy.asarray`).
fn float_rows(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<[f32; 3]>> {
    let arr = obj.py().import("numpy")?.call_method1("asarray", (obj, "float32"))?;
    let arr = arr
        .cast_into::<PyArray2<f32>>()
        .map_err(|_| invalid_data(format!("{what}: expected an [N, 3] array of numbers")))?;
    read_rows(&arr, what)
}

/// `[N, 3]` rows of a uint8 array.
fn byte_rows(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<[u8; 3]>> {
    let arr = obj
        .cast::<PyArray2<u8>>()
        .map_err(|_| invalid_data(format!("{what}: expected an [N, 3] uint8 array (RGB 0-255)")))?;
    read_rows(arr, what)
}

fn format(ascii: bool) -> PlyFormat {
    if ascii {
        PlyFormat::Ascii
    } else {
        PlyFormat::BinaryLittleEndian
    }
}

/// Writes points, normals and colours (each `[N, 3]`: numbers, numbers, uint8) as PLY.
fn write_points(
    py: Python<'_>,
    path: PathBuf,
    inputs: &Inputs,
    points: &Bound<'_, PyAny>,
    normals: &Bound<'_, PyAny>,
    colors: &Bound<'_, PyAny>,
    ascii: bool,
) -> PyResult<()> {
    let p = float_rows(points, "points")?;
    let n = float_rows(normals, "normals")?;
    let c = byte_rows(colors, "colors")?;
    py.detach(|| {
        check_outputs(&[Output::file("path", &path)], inputs)?;
        ply::write_ply_points(&path, &p, &n, &c, format(ascii))
    })
    .map_err(to_py)
}

#[pymethods]
impl PyCloud {
    /// Writes the cloud as PLY (x, y, z, nx, ny, nz, red, green, blue), binary little-endian
    /// unless ``ascii``, atomically; the file ``cdsmvs-run --out`` writes.
    #[pyo3(signature = (path, *, ascii=false))]
    fn write_ply(&self, py: Python<'_>, path: PathBuf, ascii: bool) -> PyResult<()> {
        write_points(
            py,
            path,
            &self.inputs,
            self.points.bind(py).as_any(),
            self.normals.bind(py).as_any(),
            self.colors.bind(py).as_any(),
            ascii,
        )
    }

    /// Writes the cloud as a COLMAP sparse model into the folder ``path`` (``cameras.bin``,
    /// ``images.bin``, ``points3D.bin`` and ``points3D.ply`` with normals; what ``cdsmvs-run
    /// --sparse-out`` writes, readable by ``pycolmap.Reconstruction(path)``): the images of the
    /// fused views of ``scene`` (the scene given to :func:`fuse`) with their own names and cameras,
    /// the points with their colours and tracks. ``max_points`` keeps at most that many points,
    /// evenly over the cloud. Returns the numbers of images, points and track elements written.
    #[pyo3(signature = (path, scene, *, max_points=None))]
    fn write_sparse_model(
        &self,
        py: Python<'_>,
        path: PathBuf,
        scene: &Bound<'_, PyScene>,
        #[pyo3(from_py_with = number)] max_points: Option<usize>,
    ) -> PyResult<(usize, usize, usize)> {
        let scene = &scene.get().scene;
        let refs: Vec<usize> = self.sources.iter().map(|(r, _)| *r).collect();
        if let Some(&r) = refs.iter().find(|&&r| r >= scene.views.len()) {
            return Err(invalid_data(format!(
                "the cloud was fused from view {r}, but this scene has {} views; pass the scene given to fuse()",
                scene.views.len()
            )));
        }
        let names = image_names(scene, &refs);
        let images: Vec<SparseImage> = self
            .sources
            .iter()
            .zip(names)
            .map(|((r, cam), name)| {
                let v = &scene.views[*r];
                SparseImage {
                    name,
                    camera: v.camera.clone(),
                    width: v.width,
                    height: v.height,
                    track_camera: cam.clone(),
                    lens: v.undistortion.as_ref().map(|u| u.source.clone()),
                }
            })
            .collect();
        let opts = SparseModelOptions { max_points };
        let model = py
            .detach(|| {
                check_outputs(&[Output::tree("path", &path)], &self.inputs)?;
                write_sparse_model(&path, &images, &self.fused, &opts)
            })
            .map_err(to_py)?;
        Ok((model.num_images, model.num_points, model.num_observations))
    }

    fn __len__(&self, py: Python<'_>) -> usize {
        self.points.bind(py).shape()[0]
    }

    fn __repr__(&self, py: Python<'_>) -> String {
        format!("Cloud({} points)", self.__len__(py))
    }
}

/// Fuses the depth maps of ``estimates`` (of views of ``scene``) into one point cloud, as
/// ``cdsmvs-run`` does after estimating: first each depth map loses the depths within
/// ``range_end_mask`` base intervals of either end of its range and, with ``volume_crop``, those
/// outside the scene's volume; then ``method`` ``"gipuma"`` (``prob_thresholds``,
/// ``disp_thresh``, ``num_consistent``, ``normal_thresh``) or ``"consistency"``
/// (``prob_thresholds``, ``reproj_px``, ``rel_depth``, ``min_views``) with the same defaults as
/// the command's options. Every estimate is checked against every other.
#[pyfunction]
#[pyo3(signature = (scene, estimates, *, method="gipuma", prob_thresholds=None, disp_thresh=None,
                    num_consistent=None, normal_thresh=None, reproj_px=None, rel_depth=None,
                    min_views=None, range_end_mask=None, volume_crop=true))]
#[allow(clippy::too_many_arguments)]
pub fn fuse(
    py: Python<'_>,
    scene: &Bound<'_, PyScene>,
    estimates: Vec<Bound<'_, PyEstimate>>,
    method: &str,
    #[pyo3(from_py_with = number)] prob_thresholds: Option<Vec<f32>>,
    #[pyo3(from_py_with = number)] disp_thresh: Option<f32>,
    #[pyo3(from_py_with = number)] num_consistent: Option<usize>,
    #[pyo3(from_py_with = number)] normal_thresh: Option<f32>,
    #[pyo3(from_py_with = number)] reproj_px: Option<f32>,
    #[pyo3(from_py_with = number)] rel_depth: Option<f32>,
    #[pyo3(from_py_with = number)] min_views: Option<usize>,
    #[pyo3(from_py_with = number)] range_end_mask: Option<f64>,
    volume_crop: bool,
) -> PyResult<PyCloud> {
    let scene = &scene.get().scene;
    let method = match method {
        "gipuma" => {
            let d = GipumaOptions::default();
            refuse_given(
                [
                    ("reproj_px", reproj_px.is_some()),
                    ("rel_depth", rel_depth.is_some()),
                    ("min_views", min_views.is_some()),
                ],
                "is a consistency-fusion option; pass method=\"consistency\"",
            )?;
            FusionMethod::Gipuma(GipumaOptions {
                prob_thresholds: prob_thresholds.unwrap_or(d.prob_thresholds),
                disp_thresh: disp_thresh.unwrap_or(d.disp_thresh),
                num_consistent: num_consistent.unwrap_or(d.num_consistent),
                normal_thresh_deg: normal_thresh.or(d.normal_thresh_deg),
            })
        }
        "consistency" => {
            let d = ConsistencyOptions::default();
            refuse_given(
                [
                    ("disp_thresh", disp_thresh.is_some()),
                    ("num_consistent", num_consistent.is_some()),
                    ("normal_thresh", normal_thresh.is_some()),
                ],
                "is a Gipuma-fusion option; pass method=\"gipuma\"",
            )?;
            FusionMethod::Consistency(ConsistencyOptions {
                prob_thresholds: prob_thresholds.unwrap_or(d.prob_thresholds),
                min_views: min_views.unwrap_or(d.min_views),
                reproj_px: reproj_px.unwrap_or(d.reproj_px),
                rel_depth: rel_depth.unwrap_or(d.rel_depth),
            })
        }
        other => return Err(invalid_option("method", other, "must be \"gipuma\" or \"consistency\"")),
    };
    method.validate().map_err(to_py)?;
    let d = DepthMask::default();
    let mask = DepthMask {
        range_end_intervals: range_end_mask.unwrap_or(d.range_end_intervals),
        crop_to_volume: volume_crop,
    };
    mask.validate().map_err(to_py)?;
    if estimates.is_empty() {
        return Err(invalid_data("fuse: no estimates given"));
    }
    let mut inputs = Vec::with_capacity(estimates.len());
    let mut sources = Vec::with_capacity(estimates.len());
    for e in &estimates {
        let e = e.get();
        let same = scene.views.get(e.reference).is_some_and(|v| v.name == e.name);
        if !same {
            return Err(invalid_data(format!(
                "the estimate of view {} {:?} is not of a view of this scene ({} views)",
                e.reference,
                e.name,
                scene.views.len()
            )));
        }
        let (est, colors) = e.to_rust(py)?;
        sources.push((est.reference, est.camera.clone()));
        inputs.push((est, colors));
    }
    // Fusion's working memory (its copies of the depth maps, the texels, the marks, the points)
    // is allocated fallibly by the library: an embedder near its limit gets the error naming
    // what was refused, not an abort.
    let cloud = py
        .detach(|| {
            // As `pipeline::fusion_view_masked`, from the estimates' arrays as they are now.
            let views: Vec<FusionView> = inputs
                .into_iter()
                .map(|(est, colors)| {
                    let name = scene.views[est.reference].name.clone();
                    let mut depth = cdsmvs::limits::try_copy(est.depth.view(), || {
                        format!("the depth map of view {name} for fusion")
                    })?;
                    mask_depth(&mut depth, &est.camera, &est.range, scene.volume.as_ref(), &mask);
                    Ok(FusionView {
                        camera: est.camera.clone(),
                        depth,
                        confidence: (0..est.stages.len())
                            .map(|s| est.confidence_full(s))
                            .collect::<cdsmvs::Result<_>>()?,
                        colors,
                        normals: None,
                        name,
                    })
                })
                .collect::<cdsmvs::Result<_>>()?;
            // Tracks leave the points as `fuse` makes them; they feed `write_sparse_model`.
            let cloud = fuse_with_tracks(&views, None, &method)?;
            cdsmvs::pipeline::check_cloud_not_empty(&cloud.summary)?;
            Ok(cloud)
        })
        .map_err(to_py)?;
    Ok(PyCloud::new(py, cloud, sources, Inputs::of_scene(scene)))
}

/// Writes ``cloud`` (a :class:`Cloud`) as PLY; see :meth:`Cloud.write_ply`.
#[pyfunction]
#[pyo3(signature = (path, cloud, *, ascii=false))]
pub fn write_ply(py: Python<'_>, path: PathBuf, cloud: &Bound<'_, PyCloud>, ascii: bool) -> PyResult<()> {
    cloud.get().write_ply(py, path, ascii)
}

/// Writes arrays as PLY: ``points`` and ``normals`` ``[N, 3]`` (stored as float32), ``colors``
/// uint8 ``[N, 3]``, binary little-endian unless ``ascii``, atomically.
#[pyfunction]
#[pyo3(signature = (path, points, normals, colors, *, ascii=false))]
pub fn write_ply_points(
    py: Python<'_>,
    path: PathBuf,
    points: &Bound<'_, PyAny>,
    normals: &Bound<'_, PyAny>,
    colors: &Bound<'_, PyAny>,
    ascii: bool,
) -> PyResult<()> {
    write_points(py, path, &Inputs::default(), points, normals, colors, ascii)
}

/// An error for the first of `options` (name, given) that was given: it belongs to the other
/// fusion method (`msg` says which).
fn refuse_given<const N: usize>(options: [(&'static str, bool); N], msg: &str) -> PyResult<()> {
    match options.iter().find(|(_, given)| *given) {
        Some((name, _)) => Err(invalid_option(name, "given", msg)),
        None => Ok(()),
    }
}
