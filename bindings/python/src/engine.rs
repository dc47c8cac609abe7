//! `Engine` and `Estimate`: depth maps of a scene's views.

use std::path::PathBuf;

use cdsmvs::engine::cascade::BaseRange;
use cdsmvs::engine::{
    BackendKind, DepthEstimate, Engine, EngineOptions, Resolution, StageOutput, Timings, WarpPath,
};
use cdsmvs::io::models::{default_models_search, ModelSet, ModelsSearch};
use cdsmvs::io::outputs::{check_outputs, Inputs, Output};
use cdsmvs::native::{ConvAlgorithm, CpuLevel, Precision};
use cdsmvs::onnx::Device;
use cdsmvs::pipeline::{depth_output_paths, reference_colors, write_depth_outputs};
use cdsmvs::Camera;
use ndarray::{Array2, Array3};
use numpy::{PyArray2, PyArray3, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::errors::{invalid_data, invalid_option, number, to_py};
use crate::scene::{extrinsic_array, k_array, PyScene};

/// CDS-MVSNet on ONNX Runtime: depth maps of the views of a :class:`Scene`.
///
/// ``models`` is a folder of exported graphs with their ``manifest.json`` (``python -m
/// cdsmvs.export --out DIR``, ``make published-models``), or the name of a set fetched with
/// :func:`get_models` (``"both_dtu_blended"``); left out, the default models installed
/// with this package (the wheel's ``share/cdsmvs/models``). The keywords are the Rust
/// ``EngineOptions``, those left out keep the engine's defaults: ``views`` (per depth map,
/// reference included), ``numdepth``, ``ndepths``, ``ratios``, ``interval_scale``, ``threads``
/// (0: one per core), ``temperature``, ``ort_library`` (default: :func:`find_onnxruntime`),
/// ``backend`` (``"auto"``, ``"native"``, ``"onnx"``), ``lean_memory`` (``None``: above 1 MP
/// network inputs; trades time for peak memory, same results), ``device`` (``"cpu"``,
/// ``"cuda:0"``, ``"tensorrt:0"``, ``"openvino"``, ``"coreml"``: one device), ``warp``
/// (``"auto"``, ``"host"``, ``"graph"``: where the cost volume is built), ``cpu_level``
/// (``"auto"``, ``"avx512"``, ``"avx2"``, ``"portable"``: the native kernels' instructions), ``precision``
/// (``"fp32"``, ``"bf16"``: the native convolutions' number format, bf16 on CPUs with AVX512_BF16), ``conv``
/// (``"fast"``, ``"direct"``: Winograd convolutions in the layers where they meet the accuracy goal, or none); the network size is ``size=(w, h)``
/// (multiples of 64), else ``max_size`` (long side, rounded down to multiples of 64), with
/// ``pad=True`` keeping the pixels and padding instead of resizing.
///
/// One engine can serve many threads; its calls release the GIL.
#[pyclass(module = "cdsmvs_engine", name = "Engine", frozen)]
pub struct PyEngine {
    engine: Engine,
}

fn resolution(size: Option<(u32, u32)>, max_size: Option<u32>, pad: bool) -> PyResult<Resolution> {
    let default_max = match EngineOptions::default().resolution {
        Resolution::MaxSize(m) | Resolution::Pad { max_size: Some(m) } => m,
        _ => 1600,
    };
    Ok(match (size, pad) {
        (Some((w, h)), true) => {
            return Err(invalid_option(
                "size",
                format!("{w}x{h}"),
                "size and pad exclude each other: size resizes, pad keeps the pixels",
            ))
        }
        (Some((w, h)), false) => {
            if max_size.is_some() {
                return Err(invalid_option(
                    "max_size",
                    max_size.unwrap_or_default(),
                    "give size or max_size, not both",
                ));
            }
            Resolution::Exact(w, h)
        }
        (None, true) => Resolution::Pad { max_size: Some(max_size.unwrap_or(default_max)) },
        (None, false) => match max_size {
            Some(m) => Resolution::MaxSize(m),
            None => EngineOptions::default().resolution,
        },
    })
}

#[pymethods]
impl PyEngine {
    #[new]
    #[pyo3(signature = (models=None, *, views=None, numdepth=None, ndepths=None, ratios=None,
                        interval_scale=None, size=None, max_size=None, pad=false, threads=None,
                        temperature=None, ort_library=None, backend=None, lean_memory=None,
                        device=None, warp=None, cpu_level=None, precision=None, conv=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        models: Option<PathBuf>,
        #[pyo3(from_py_with = number)] views: Option<usize>,
        #[pyo3(from_py_with = number)] numdepth: Option<u32>,
        #[pyo3(from_py_with = number)] ndepths: Option<[usize; 3]>,
        #[pyo3(from_py_with = number)] ratios: Option<[f32; 3]>,
        #[pyo3(from_py_with = number)] interval_scale: Option<f64>,
        #[pyo3(from_py_with = number)] size: Option<(u32, u32)>,
        #[pyo3(from_py_with = number)] max_size: Option<u32>,
        pad: bool,
        #[pyo3(from_py_with = number)] threads: Option<usize>,
        #[pyo3(from_py_with = number)] temperature: Option<f64>,
        ort_library: Option<PathBuf>,
        backend: Option<&str>,
        lean_memory: Option<bool>,
        device: Option<&str>,
        warp: Option<&str>,
        cpu_level: Option<&str>,
        precision: Option<&str>,
        conv: Option<&str>,
    ) -> PyResult<Self> {
        let d = EngineOptions::default();
        // The models the wheel installed (found by the Python side from the package's record).
        let installed: Vec<PathBuf> = match &models {
            Some(_) => Vec::new(),
            None => py.import("cdsmvs_engine._install")?.call_method0("installed_models")?.extract()?,
        };
        // A name (`Engine("both_dtu_blended")`) is a set fetched by `get_models`, where it put it.
        let fetched: Option<PathBuf> = match &models {
            Some(_) => py.import("cdsmvs_engine._models")?.call_method0("fetched_root")?.extract()?,
            None => None,
        };
        let search =
            ModelsSearch { installed: &installed, fetched: fetched.as_deref(), ..ModelsSearch::default() };
        let models = default_models_search(models.as_deref(), &search).map_err(to_py)?;
        // The Python side's search first (ORT_DYLIB_PATH, this interpreter's onnxruntime wheel).
        let ort_library = match ort_library.or(d.ort_library.clone()) {
            Some(p) => Some(p),
            None => py.import("cdsmvs_engine._runtime")?.call_method0("find_onnxruntime")?.extract()?,
        };
        // `..d`: options the library gains later keep their defaults.
        #[allow(clippy::needless_update)]
        let options = EngineOptions {
            views: views.unwrap_or(d.views),
            numdepth: numdepth.unwrap_or(d.numdepth),
            ndepths: ndepths.unwrap_or(d.ndepths),
            ratios: ratios.unwrap_or(d.ratios),
            interval_scale: interval_scale.unwrap_or(d.interval_scale),
            resolution: resolution(size, max_size, pad)?,
            threads: threads.unwrap_or(d.threads),
            temperature: temperature.unwrap_or(d.temperature),
            ort_library,
            backend: match backend {
                Some(b) => b.parse::<BackendKind>().map_err(to_py)?,
                None => d.backend,
            },
            lean_memory: lean_memory.or(d.lean_memory),
            device: match device {
                Some(t) => t.parse::<Device>().map_err(to_py)?,
                None => d.device,
            },
            warp: match warp {
                Some(t) => t.parse::<WarpPath>().map_err(to_py)?,
                None => d.warp,
            },
            cpu_level: match cpu_level {
                Some(t) => t.parse::<CpuLevel>().map_err(to_py)?,
                None => d.cpu_level,
            },
            precision: match precision {
                Some(t) => t.parse::<Precision>().map_err(to_py)?,
                None => d.precision,
            },
            conv: match conv {
                Some(t) => t.parse::<ConvAlgorithm>().map_err(to_py)?,
                None => d.conv,
            },
            ..d
        };
        let engine = py
            .detach(|| -> cdsmvs::Result<Engine> {
                options.validate()?;
                if options.threads > 0 {
                    // As `cdsmvs-run --threads N`: the Rust side's pool is the process's, set once.
                    rayon::ThreadPoolBuilder::new().num_threads(options.threads).build_global().ok();
                }
                Engine::new(ModelSet::open(&models)?, options)
            })
            .map_err(to_py)?;
        Ok(Self { engine })
    }

    /// Estimates the depth of view ``reference`` of ``scene`` (an index, or a view name) from its
    /// best ``views - 1`` sources: loads and resizes the images, runs the network.
    fn estimate(
        &self,
        py: Python<'_>,
        scene: &Bound<'_, PyScene>,
        reference: &Bound<'_, PyAny>,
    ) -> PyResult<PyEstimate> {
        let scene = scene.get();
        let reference = match reference.extract::<usize>() {
            Ok(i) => i,
            Err(_) => match reference.extract::<String>() {
                Ok(name) => scene
                    .scene
                    .views
                    .iter()
                    .position(|v| v.name == name)
                    .ok_or_else(|| invalid_data(format!("no view named {name:?} in the scene")))?,
                Err(_) => {
                    return Err(invalid_data("reference: give a view index (int >= 0) or a view name (str)"))
                }
            },
        };
        let engine = &self.engine;
        let (est, colors, view_indices) = py
            .detach(|| -> cdsmvs::Result<_> {
                let problem =
                    scene.images.with_cache(|cache| engine.problem_cached(&scene.scene, reference, cache))?;
                let est = engine.estimate(&problem)?;
                let (h, w) = est.depth.dim();
                let colors = reference_colors(&problem, h, w)?;
                Ok((est, colors, problem.view_indices))
            })
            .map_err(to_py)?;
        let name = scene.scene.views[reference].name.clone();
        let mut est = PyEstimate::new(py, est, colors, view_indices, name);
        est.inputs = cdsmvs::io::outputs::Inputs::of_scene(&scene.scene);
        Ok(est)
    }

    /// The options in force, as a dict of the Rust ``EngineOptions`` fields.
    #[getter]
    fn options<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let o = self.engine.options();
        let d = PyDict::new(py);
        d.set_item("views", o.views)?;
        d.set_item("numdepth", o.numdepth)?;
        d.set_item("ndepths", o.ndepths)?;
        d.set_item("ratios", o.ratios)?;
        d.set_item("interval_scale", o.interval_scale)?;
        match o.resolution {
            Resolution::Exact(w, h) => d.set_item("size", (w, h))?,
            Resolution::MaxSize(m) => d.set_item("max_size", m)?,
            Resolution::Pad { max_size } => {
                d.set_item("pad", true)?;
                d.set_item("max_size", max_size)?;
            }
        }
        d.set_item("threads", o.threads)?;
        d.set_item("temperature", o.temperature)?;
        d.set_item("ort_library", o.ort_library.clone())?;
        d.set_item("backend", o.backend.name())?;
        d.set_item("lean_memory", o.lean_memory)?;
        d.set_item("device", o.device.name())?;
        d.set_item("warp", o.warp.name())?;
        d.set_item("cpu_level", o.cpu_level.name())?;
        d.set_item("precision", o.precision.name())?;
        d.set_item("conv", o.conv.name())?;
        Ok(d)
    }

    /// The folder of the graphs in use.
    #[getter]
    fn models(&self) -> PathBuf {
        self.engine.models().dir.clone()
    }

    /// The backend computing the network: ``"native"`` (the engine's AVX-512 or AVX2+FMA kernels) or
    /// ``"onnx"`` (the exported graphs through ONNX Runtime); ``backend="auto"`` resolved.
    #[getter]
    fn backend(&self) -> &'static str {
        self.engine.backend().name()
    }

    fn __repr__(&self) -> String {
        format!("Engine({:?})", self.engine.models().dir.display().to_string())
    }
}

/// The depth map of one reference view, with its stage outputs, camera and colours.
///
/// The arrays are numpy's own (the engine's buffers handed over, not copied); :func:`fuse` reads
/// them as they are when called, so edits to ``depth`` (e.g. setting unwanted depths to 0) are
/// fused as edited.
#[pyclass(module = "cdsmvs_engine", name = "Estimate", frozen)]
pub struct PyEstimate {
    /// Refined depth ``[H, W]`` float32 at the network size (z in the camera frame; 0: none).
    #[pyo3(get)]
    depth: Py<PyArray2<f32>>,
    /// Per cascade stage, coarse to fine, its depth at the stage's resolution.
    #[pyo3(get)]
    stage_depths: Vec<Py<PyArray2<f32>>>,
    /// Per cascade stage, coarse to fine, its confidence in [0, 1] at the stage's resolution.
    #[pyo3(get)]
    confidences: Vec<Py<PyArray2<f32>>>,
    /// The reference image at the depth map's size, ``[H, W, 3]`` uint8 RGB.
    #[pyo3(get)]
    colors: Py<PyArray3<u8>>,
    /// Index of the reference view in its scene.
    #[pyo3(get)]
    pub reference: usize,
    /// Name of the reference view.
    #[pyo3(get)]
    pub name: String,
    /// Scene indices of the views used, reference first.
    #[pyo3(get)]
    view_indices: Vec<usize>,
    pub camera: Camera,
    pub range: BaseRange,
    timings: Timings,
    /// The files and image folders of the scene it was estimated from, which no output may
    /// overwrite or write into.
    pub inputs: Inputs,
}

impl PyEstimate {
    fn new(
        py: Python<'_>,
        est: DepthEstimate,
        colors: Array3<u8>,
        view_indices: Vec<usize>,
        name: String,
    ) -> Self {
        let DepthEstimate { depth, camera, stages, range, reference, timings } = est;
        let mut stage_depths = Vec::with_capacity(stages.len());
        let mut confidences = Vec::with_capacity(stages.len());
        for StageOutput { depth, confidence } in stages {
            stage_depths.push(PyArray2::from_owned_array(py, depth).unbind());
            confidences.push(PyArray2::from_owned_array(py, confidence).unbind());
        }
        Self {
            depth: PyArray2::from_owned_array(py, depth).unbind(),
            stage_depths,
            confidences,
            colors: PyArray3::from_owned_array(py, colors).unbind(),
            reference,
            name,
            view_indices,
            camera,
            range,
            timings,
            inputs: Inputs::default(),
        }
    }

    /// The library's estimate rebuilt from the arrays as they are now (copied), checked.
    pub fn to_rust(&self, py: Python<'_>) -> PyResult<(DepthEstimate, Array3<u8>)> {
        // Copies the system may refuse: the named error, not an abort (numpy's `to_owned_array`
        // allocates infallibly).
        let copy = |what: &str, a: &Py<PyArray2<f32>>| -> PyResult<Array2<f32>> {
            let a = a.bind(py).readonly();
            cdsmvs::limits::try_copy(a.as_array(), || {
                format!("the {what} of the estimate of view {}", self.name)
            })
            .map_err(to_py)
        };
        let depth = copy("depth", &self.depth)?;
        let (h, w) = depth.dim();
        let colors = self.colors.bind(py).readonly();
        let colors = cdsmvs::limits::try_copy(colors.as_array(), || {
            format!("the colours of the estimate of view {}", self.name)
        })
        .map_err(to_py)?;
        if colors.dim() != (h, w, 3) {
            return Err(invalid_data(format!(
                "estimate of view {}: colors are {:?} but the depth is {h}x{w}; they must match ([H, W, 3])",
                self.name,
                colors.shape()
            )));
        }
        let mut stages = Vec::with_capacity(self.confidences.len());
        for (s, (d, c)) in self.stage_depths.iter().zip(&self.confidences).enumerate() {
            let confidence = copy("confidence", c)?;
            if confidence.is_empty() {
                return Err(invalid_data(format!(
                    "estimate of view {}: stage {} confidence is empty",
                    self.name,
                    s + 1
                )));
            }
            stages.push(StageOutput { depth: copy("stage depth", d)?, confidence });
        }
        let est = DepthEstimate {
            depth,
            camera: self.camera.clone(),
            stages,
            range: self.range,
            reference: self.reference,
            timings: self.timings.clone(),
        };
        Ok((est, colors))
    }
}

#[pymethods]
impl PyEstimate {
    /// The 3x3 intrinsics of the depth map's grid (float64).
    #[getter(K)]
    fn intrinsics<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        k_array(py, &self.camera)
    }

    /// The 4x4 world-to-camera matrix of the reference view (float64).
    #[getter]
    fn world_to_camera<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        extrinsic_array(py, &self.camera)
    }

    /// ``(depth_min, depth_max)`` of the base hypotheses searched.
    #[getter]
    fn depth_range(&self) -> (f64, f64) {
        (self.range.depth_min, self.range.depth_max)
    }

    /// The spacing of the base hypotheses (after ``interval_scale``).
    #[getter]
    fn depth_interval(&self) -> f64 {
        self.range.interval
    }

    /// Seconds spent per part: ``features``, ``warp``, ``visibility``, ``regularisation``,
    /// ``refine`` and ``total`` (the network's time, without loading the images).
    #[getter]
    fn timings<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let t = &self.timings;
        let d = PyDict::new(py);
        for (k, v) in [
            ("features", t.features),
            ("warp", t.warp),
            ("visibility", t.visibility),
            ("regularisation", t.regularisation),
            ("refine", t.refine),
            ("total", t.total),
        ] {
            d.set_item(k, v)?;
        }
        Ok(d)
    }

    /// Stage ``stage``'s confidence (0, 1 or 2) resized, nearest, to the depth map's grid.
    fn confidence_full<'py>(
        &self,
        py: Python<'py>,
        #[pyo3(from_py_with = number)] stage: usize,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let n = self.confidences.len();
        if stage >= n {
            return Err(invalid_option("stage", stage, &format!("the estimate has stages 0..{n}")));
        }
        let (est, _) = self.to_rust(py)?;
        let full: Array2<f32> = py.detach(|| est.confidence_full(stage)).map_err(to_py)?;
        Ok(PyArray2::from_owned_array(py, full))
    }

    /// Writes the depth maps as ``cdsmvs-run --depth-dir`` does: ``NAME.pfm`` and ``NAME.exr``
    /// (depth), ``NAME.png`` (colourised), ``NAME_conf{1,2,3}.pfm`` and ``NAME_conf.png``, each
    /// atomically, into ``directory`` (created). Returns the PFM's path.
    fn write_depth_maps(&self, py: Python<'_>, directory: PathBuf) -> PyResult<PathBuf> {
        let (est, _) = self.to_rust(py)?;
        let name = self.name.clone();
        let inputs = &self.inputs;
        let files = py
            .detach(|| -> cdsmvs::Result<_> {
                let out = Output::files("directory", &directory, depth_output_paths(&directory, &name));
                check_outputs(&[out], inputs)?;
                write_depth_outputs(&directory, &name, &est)
            })
            .map_err(to_py)?;
        Ok(files.pfm)
    }

    fn __repr__(&self, py: Python<'_>) -> String {
        let shape = self.depth.bind(py).shape().to_vec();
        let (h, w) = (shape[0], shape[1]);
        format!("Estimate(view {} {:?}, {w}x{h}, {:.3} s)", self.reference, self.name, self.timings.total)
    }
}
