//! The depth estimator: one reference view in, its refined depth and stage confidences out.
//!
//! The network runs as exported ONNX graphs; everything between the calls (epipoles, per-level
//! cameras, the hypothesis schedule, homography warping and the accumulation over source views)
//! is done here.

use std::path::PathBuf;
use std::sync::Mutex;
use std::time::Instant;

use nalgebra::Matrix4;
use ndarray::{s, Array2, Array3, Array4, ArrayView3, ArrayViewD, Axis};
use ort::session::Session;
use ort::value::TensorRef;
use rayon::prelude::*;

use crate::camera::Camera;
use crate::cascade::{stage_hypotheses, BaseRange};
use crate::epipole::half_res_epipoles;
use crate::error::{Error, Result};
use crate::image_io::{downsample_nearest2, load_rgb, network_size, pad_to_multiple, resize_bilinear};
use crate::models::ModelSet;
use crate::runtime::{environment, open_session, SessionOptions};
use crate::scene::Scene;
use crate::warp::warp_source;

/// How images are brought to the network's size (both sides multiples of 64).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Resolution {
    /// Scale so the long side is at most this many pixels, then round each side down to a
    /// multiple of 64 (intrinsics scaled to match).
    MaxSize(u32),
    /// Resize to exactly `width x height` (multiples of 64).
    Exact(u32, u32),
    /// Keep the pixels (scaled down only past `max_size`) and pad bottom/right with zeros to a
    /// multiple of 64; outputs are cropped back.
    Pad { max_size: Option<u32> },
}

/// Options of the depth estimator. [`EngineOptions::validate`] checks them.
#[derive(Debug, Clone)]
pub struct EngineOptions {
    /// Views per depth map, the reference included.
    pub views: usize,
    /// Base hypotheses spanning the depth range.
    pub numdepth: u32,
    /// Hypotheses per cascade stage.
    pub ndepths: [usize; 3],
    /// Interval ratios per stage (stage 1's is unused: it spans the whole range).
    pub ratios: [f32; 3],
    /// Factor on the cam files' depth interval (DTU evaluation 1.06).
    pub interval_scale: f64,
    pub resolution: Resolution,
    /// Threads for ONNX Runtime and the Rust side (0: one per core).
    pub threads: usize,
    /// Softmax temperature of the dynamic convolutions; must equal the graphs' (baked in at export).
    pub temperature: f64,
    /// An explicit ONNX Runtime library; otherwise it is searched for.
    pub ort_library: Option<PathBuf>,
}

impl Default for EngineOptions {
    fn default() -> Self {
        Self {
            views: 5,
            numdepth: 192,
            ndepths: [48, 32, 8],
            ratios: [4.0, 1.5, 0.75],
            interval_scale: 1.0,
            resolution: Resolution::MaxSize(1600),
            threads: 0,
            temperature: 0.01,
            ort_library: None,
        }
    }
}

fn invalid(name: &'static str, value: impl ToString, msg: impl Into<String>) -> Error {
    Error::InvalidOption { name, value: value.to_string(), msg: msg.into() }
}

impl EngineOptions {
    /// Check every option; the error names the option, its value and what is accepted.
    pub fn validate(&self) -> Result<()> {
        if self.views < 2 {
            return Err(invalid("views", self.views, "needs the reference and at least one source view"));
        }
        if self.numdepth < 2 {
            return Err(invalid("numdepth", self.numdepth, "needs at least 2 base hypotheses (default 192)"));
        }
        for (s, &d) in self.ndepths.iter().enumerate() {
            if d == 0 || d % 8 != 0 {
                return Err(invalid(
                    "ndepths",
                    format!("{:?}", self.ndepths),
                    format!("stage {} has {d} hypotheses; each stage needs a positive multiple of 8", s + 1),
                ));
            }
        }
        if self.ratios.iter().any(|r| !(r.is_finite() && *r > 0.0)) {
            return Err(invalid("ratios", format!("{:?}", self.ratios), "interval ratios must be positive"));
        }
        if !(self.interval_scale.is_finite() && self.interval_scale > 0.0) {
            return Err(invalid("interval_scale", self.interval_scale, "must be a positive number"));
        }
        match self.resolution {
            Resolution::MaxSize(m) if m < 64 => {
                return Err(invalid("max_size", m, "must be at least 64 pixels"));
            }
            Resolution::Exact(w, h) if w == 0 || h == 0 || w % 64 != 0 || h % 64 != 0 => {
                return Err(invalid("size", format!("{w}x{h}"), "both sides must be positive multiples of 64"));
            }
            Resolution::Pad { max_size: Some(m) } if m < 64 => {
                return Err(invalid("max_size", m, "must be at least 64 pixels"));
            }
            _ => {}
        }
        if !(self.temperature.is_finite() && self.temperature > 0.0) {
            return Err(invalid("temperature", self.temperature, "must be positive (default 0.01)"));
        }
        Ok(())
    }
}

/// The inputs of one depth map: view 0 is the reference.
#[derive(Debug, Clone)]
pub struct DepthProblem {
    /// `[3, H, W]` images in `[0, 1]` at the network size.
    pub images: Vec<Array3<f32>>,
    /// Cameras at the network size.
    pub cameras: Vec<Camera>,
    /// Base depth range of the reference view.
    pub range: BaseRange,
    /// Reference view index in the scene (for naming outputs).
    pub reference: usize,
    /// Scene indices of the views, reference first.
    pub view_indices: Vec<usize>,
    /// `(width, height)` of the image content when it was padded; outputs are cropped to it.
    pub content_size: Option<(usize, usize)>,
}

/// A stage's depth and confidence at the stage's resolution.
#[derive(Debug, Clone)]
pub struct StageOutput {
    pub depth: Array2<f32>,
    pub confidence: Array2<f32>,
}

/// Seconds spent in each part of an estimate.
#[derive(Debug, Clone, Default)]
pub struct Timings {
    pub features: f64,
    pub warp: f64,
    pub pair_graphs: f64,
    pub regularisation: f64,
    pub refine: f64,
    pub total: f64,
}

/// The depth of one reference view.
#[derive(Debug, Clone)]
pub struct DepthEstimate {
    /// Refined depth at the network size `[H, W]` (cropped when padded).
    pub depth: Array2<f32>,
    /// Camera of `depth`.
    pub camera: Camera,
    /// Per-stage outputs, coarse to fine.
    pub stages: Vec<StageOutput>,
    pub range: BaseRange,
    pub reference: usize,
    pub timings: Timings,
}

impl DepthEstimate {
    /// Stage `s` confidence resized (nearest) to the refined depth's grid.
    pub fn confidence_full(&self, s: usize) -> Array2<f32> {
        let (h, w) = self.depth.dim();
        let c = &self.stages[s].confidence;
        let (ch, cw) = c.dim();
        Array2::from_shape_fn((h, w), |(y, x)| c[[(y * ch / h).min(ch - 1), (x * cw / w).min(cw - 1)]])
    }
}

struct Graphs {
    feature: Mutex<Session>,
    pair: [Mutex<Session>; 3],
    reg: [Mutex<Session>; 3],
    refine: Mutex<Session>,
}

/// CDS-MVSNet on ONNX Runtime. Cheap to share across threads; graph calls are serialised.
pub struct Engine {
    options: EngineOptions,
    models: ModelSet,
    graphs: Graphs,
}

fn ort_err(what: &str) -> impl Fn(ort::Error) -> Error + '_ {
    move |e| Error::Runtime(format!("{what}: {e}"))
}

fn lock(m: &Mutex<Session>) -> std::sync::MutexGuard<'_, Session> {
    // A poisoned lock only means another thread panicked mid-call; the session itself is intact.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn stage_projection(cam: &Camera, f: f64) -> Matrix4<f64> {
    cam.scaled(f, f).projection()
}

/// Feature graph outputs for one batch: per stage `(features [N,C,H,W], curvature [N,1,H,W])`.
type FeatureMaps = Vec<(Array4<f32>, Array4<f32>)>;

impl Engine {
    /// Load ONNX Runtime and open every graph of `models`.
    pub fn new(models: ModelSet, options: EngineOptions) -> Result<Self> {
        options.validate()?;
        let baked = models.manifest.temperature;
        if (baked - options.temperature).abs() > 1e-12 * baked.abs().max(1.0) {
            return Err(invalid(
                "temperature",
                options.temperature,
                format!(
                    "the graphs in {} were exported with temperature {baked}; re-export with \
                     `python -m cdsmvs.export --temperature {}` or drop the option",
                    models.dir.display(),
                    options.temperature
                ),
            ));
        }
        let env = environment(options.ort_library.as_deref())?;
        let so = SessionOptions { threads: options.threads };
        let open = |key: &str| -> Result<Mutex<Session>> {
            Ok(Mutex::new(open_session(env, &models.graph_path(key)?, so)?))
        };
        let graphs = Graphs {
            feature: open("feature")?,
            pair: [open("stage1_pair")?, open("stage2_pair")?, open("stage3_pair")?],
            reg: [open("stage1_reg")?, open("stage2_reg")?, open("stage3_reg")?],
            refine: open("refine")?,
        };
        Ok(Self { options, models, graphs })
    }

    pub fn options(&self) -> &EngineOptions {
        &self.options
    }

    pub fn models(&self) -> &ModelSet {
        &self.models
    }

    /// Load and resize the reference view `reference` of `scene` and its best sources.
    pub fn problem(&self, scene: &Scene, reference: usize) -> Result<DepthProblem> {
        let view = scene
            .views
            .get(reference)
            .ok_or_else(|| Error::Scene(format!("view index {reference} is not in the scene")))?;
        let range = view.depth.ok_or_else(|| {
            Error::Scene(format!(
                "view {} has no depth range (its camera gave none); add a depth line to its cam file",
                view.name
            ))
        })?;
        let range = BaseRange::from(&range, self.options.numdepth, self.options.interval_scale)?;
        let sources: Vec<usize> = scene
            .pairs
            .get(reference)
            .map(|p| p.iter().map(|(i, _)| *i).take(self.options.views - 1).collect())
            .unwrap_or_default();
        if sources.is_empty() {
            return Err(Error::Scene(format!("view {} has no source views to match against", view.name)));
        }
        let mut indices = vec![reference];
        indices.extend(sources);
        let ref_view = &scene.views[reference];
        let (size, pad) = match self.options.resolution {
            Resolution::MaxSize(m) => (network_size(ref_view.width, ref_view.height, Some(m), None)?, false),
            Resolution::Exact(w, h) => (network_size(ref_view.width, ref_view.height, None, Some((w, h)))?, false),
            Resolution::Pad { max_size } => {
                let s = max_size
                    .map(|m| (f64::from(m) / f64::from(ref_view.width.max(ref_view.height))).min(1.0))
                    .unwrap_or(1.0);
                let w = ((f64::from(ref_view.width) * s).round() as u32).max(1);
                let h = ((f64::from(ref_view.height) * s).round() as u32).max(1);
                let ns = crate::image_io::NetworkSize {
                    width: w,
                    height: h,
                    scale_x: f64::from(w) / f64::from(ref_view.width),
                    scale_y: f64::from(h) / f64::from(ref_view.height),
                };
                (ns, true)
            }
        };
        let loaded: Vec<Result<(Array3<f32>, Camera)>> = indices
            .par_iter()
            .map(|&i| {
                let v = &scene.views[i];
                let img = load_rgb(&v.image_path)?;
                let (_, h0, w0) = img.dim();
                let (tw, th) = (size.width as usize, size.height as usize);
                let img = if (h0, w0) == (th, tw) { img } else { resize_bilinear(&img, th, tw) };
                let cam = v.camera.scaled(tw as f64 / w0 as f64, th as f64 / h0 as f64);
                let img = if pad { pad_to_multiple(&img, 64) } else { img };
                Ok((img, cam))
            })
            .collect();
        let mut images = Vec::with_capacity(indices.len());
        let mut cameras = Vec::with_capacity(indices.len());
        for r in loaded {
            let (i, c) = r?;
            images.push(i);
            cameras.push(c);
        }
        let content_size = pad.then_some((size.width as usize, size.height as usize));
        Ok(DepthProblem { images, cameras, range, reference, view_indices: indices, content_size })
    }

    fn run_features(&self, batch: &Array4<f32>, epipoles: &Array2<f32>) -> Result<FeatureMaps> {
        let mut sess = lock(&self.graphs.feature);
        let outputs = sess
            .run(ort::inputs![
                "image" => TensorRef::from_array_view(batch.view()).map_err(ort_err("feature input"))?,
                "epipole" => TensorRef::from_array_view(epipoles.view()).map_err(ort_err("feature input"))?,
            ])
            .map_err(ort_err("feature graph"))?;
        let mut maps = Vec::with_capacity(3);
        for s in 1..=3 {
            let f = to_array4(outputs[format!("feature{s}").as_str()].try_extract_array::<f32>(), "feature")?;
            let c = to_array4(outputs[format!("curvature{s}").as_str()].try_extract_array::<f32>(), "curvature")?;
            maps.push((f, c));
        }
        Ok(maps)
    }

    /// Estimate the depth of `problem`'s reference view.
    pub fn estimate(&self, problem: &DepthProblem) -> Result<DepthEstimate> {
        let t_all = Instant::now();
        let mut timings = Timings::default();
        let v = problem.images.len();
        if v < 2 || problem.cameras.len() != v {
            return Err(Error::Scene("a depth problem needs a reference and at least one source".into()));
        }
        let (_, hh, ww) = problem.images[0].dim();
        if hh % 64 != 0 || ww % 64 != 0 {
            return Err(invalid("image size", format!("{ww}x{hh}"), "network input sides must be multiples of 64"));
        }
        for (i, img) in problem.images.iter().enumerate() {
            if img.dim() != (3, hh, ww) {
                return Err(Error::Scene(format!(
                    "view {i} of the problem is {:?}, the reference is [3, {hh}, {ww}]; resize all views alike",
                    img.dim()
                )));
            }
        }
        let (h, w) = (hh / 2, ww / 2);
        let npairs = v - 1;

        // Features of every pair in one batch: reference copies first, then the sources.
        let t = Instant::now();
        let halves: Vec<Array3<f32>> = problem.images.iter().map(downsample_nearest2).collect();
        let mut batch = Array4::<f32>::zeros((2 * npairs, 3, h, w));
        let mut epis = Array2::<f32>::zeros((2 * npairs, 3));
        for i in 0..npairs {
            let e = half_res_epipoles(&problem.cameras[0], &problem.cameras[i + 1]);
            batch.index_axis_mut(Axis(0), i).assign(&halves[0]);
            batch.index_axis_mut(Axis(0), npairs + i).assign(&halves[i + 1]);
            epis.row_mut(i).assign(&ndarray::arr1(&e.reference.to_f32()));
            epis.row_mut(npairs + i).assign(&ndarray::arr1(&e.source.to_f32()));
        }
        let feats = self.run_features(&batch, &epis)?;
        timings.features += t.elapsed().as_secs_f64();

        let range = problem.range;
        let mut stages: Vec<StageOutput> = Vec::with_capacity(3);
        let scales = [0.125, 0.25, 0.5];
        let ref_projections: Vec<Matrix4<f64>> =
            scales.iter().map(|&f| stage_projection(&problem.cameras[0], f)).collect();
        for s in 0..3 {
            let (fmap, cmap) = &feats[s];
            let (_, c, hs, ws) = fmap.dim();
            let d = self.options.ndepths[s];
            let prev = stages.last().map(|st| st.depth.view());
            let hyp = stage_hypotheses(&range, s + 1, prev, d, self.options.ratios[s], hh, ww)?;
            if hyp.dim() != (d, hs, ws) {
                return Err(Error::Model(format!(
                    "stage {} features are {hs}x{ws} but the hypotheses are {:?}; the graphs do not fit the engine",
                    s + 1,
                    hyp.dim()
                )));
            }
            let n = c * d * hs * ws;
            let mut volume = vec![0f32; n];
            let mut vis_sum = vec![0f32; hs * ws];
            let mut warped = vec![0f32; n];
            let inv_ref = ref_projections[s].try_inverse().ok_or_else(|| {
                Error::Scene(format!("reference camera of view {} is singular", problem.reference))
            })?;
            for i in 0..npairs {
                let t = Instant::now();
                let src_proj = stage_projection(&problem.cameras[i + 1], scales[s]);
                let m = src_proj * inv_ref;
                let src = fmap.index_axis(Axis(0), npairs + i);
                warp_source(src, &m, hyp.view(), &mut warped)?;
                timings.warp += t.elapsed().as_secs_f64();

                let t = Instant::now();
                let ref_feat = fmap.slice(s![i..i + 1, .., .., ..]);
                let ref_curv = cmap.slice(s![i..i + 1, .., .., ..]);
                let mut sess = lock(&self.graphs.pair[s]);
                let outputs = sess
                    .run(ort::inputs![
                        "ref_feature" => TensorRef::from_array_view(ref_feat).map_err(ort_err("pair input"))?,
                        "warped" => TensorRef::from_array_view(([1usize, c, d, hs, ws], &warped[..]))
                            .map_err(ort_err("pair input"))?,
                        "ref_curvature" => TensorRef::from_array_view(ref_curv).map_err(ort_err("pair input"))?,
                    ])
                    .map_err(ort_err("pair graph"))?;
                let (_, weighted) = outputs["weighted"].try_extract_tensor::<f32>().map_err(ort_err("pair output"))?;
                let (_, vis) = outputs["vis"].try_extract_tensor::<f32>().map_err(ort_err("pair output"))?;
                if weighted.len() != n || vis.len() != hs * ws {
                    return Err(Error::Model(format!("stage {} pair graph returned unexpected sizes", s + 1)));
                }
                volume.par_chunks_mut(1 << 16).zip(weighted.par_chunks(1 << 16)).for_each(|(a, b)| {
                    for (x, y) in a.iter_mut().zip(b) {
                        *x += *y;
                    }
                });
                for (x, y) in vis_sum.iter_mut().zip(vis) {
                    *x += *y;
                }
                timings.pair_graphs += t.elapsed().as_secs_f64();
            }
            drop(warped);

            let t = Instant::now();
            let mut sess = lock(&self.graphs.reg[s]);
            let outputs = sess
                .run(ort::inputs![
                    "volume" => TensorRef::from_array_view(([1usize, c, d, hs, ws], &volume[..]))
                        .map_err(ort_err("regularisation input"))?,
                    "vis_sum" => TensorRef::from_array_view(([1usize, 1, hs, ws], &vis_sum[..]))
                        .map_err(ort_err("regularisation input"))?,
                    "hypotheses" => TensorRef::from_array_view(([1usize, d, hs, ws], hyp.as_slice().unwrap_or(&[])))
                        .map_err(ort_err("regularisation input"))?,
                ])
                .map_err(ort_err("regularisation graph"))?;
            let depth = to_array2(outputs["depth"].try_extract_array::<f32>(), hs, ws, "depth")?;
            let confidence = to_array2(outputs["confidence"].try_extract_array::<f32>(), hs, ws, "confidence")?;
            timings.regularisation += t.elapsed().as_secs_f64();
            stages.push(StageOutput { depth, confidence });
        }

        let t = Instant::now();
        let image = problem.images[0].view().insert_axis(Axis(0));
        let stage3 = stages[2].depth.view().insert_axis(Axis(0));
        let dr = [range.min_f32(), range.max_f32(), range.hypothesis_interval()];
        let refined = {
            let mut sess = lock(&self.graphs.refine);
            let outputs = sess
                .run(ort::inputs![
                    "image" => TensorRef::from_array_view(image).map_err(ort_err("refine input"))?,
                    "depth" => TensorRef::from_array_view(stage3).map_err(ort_err("refine input"))?,
                    "depth_range" => TensorRef::from_array_view(([1usize, 3], &dr[..])).map_err(ort_err("refine input"))?,
                ])
                .map_err(ort_err("refine graph"))?;
            to_array2(outputs["refined"].try_extract_array::<f32>(), hh, ww, "refined depth")?
        };
        timings.refine += t.elapsed().as_secs_f64();

        let (depth, stages) = match problem.content_size {
            Some((cw, ch)) => {
                let crop = |a: &Array2<f32>, f: usize| {
                    a.slice(s![..ch.div_ceil(f).min(a.nrows()), ..cw.div_ceil(f).min(a.ncols())]).to_owned()
                };
                let st = stages
                    .iter()
                    .zip([8usize, 4, 2])
                    .map(|(o, f)| StageOutput { depth: crop(&o.depth, f), confidence: crop(&o.confidence, f) })
                    .collect();
                (crop(&refined, 1), st)
            }
            None => (refined, stages),
        };
        timings.total = t_all.elapsed().as_secs_f64();
        Ok(DepthEstimate {
            depth,
            camera: problem.cameras[0].clone(),
            stages,
            range,
            reference: problem.reference,
            timings,
        })
    }
}

fn to_array4(r: ort::Result<ArrayViewD<'_, f32>>, what: &str) -> Result<Array4<f32>> {
    let a = r.map_err(|e| Error::Runtime(format!("{what} output: {e}")))?;
    a.into_dimensionality::<ndarray::Ix4>()
        .map(|v| v.to_owned())
        .map_err(|e| Error::Model(format!("{what} output has an unexpected shape: {e}")))
}

fn to_array2(r: ort::Result<ArrayViewD<'_, f32>>, h: usize, w: usize, what: &str) -> Result<Array2<f32>> {
    let a = r.map_err(|e| Error::Runtime(format!("{what} output: {e}")))?;
    if a.len() != h * w {
        return Err(Error::Model(format!("{what} output has shape {:?}, expected [1, {h}, {w}]", a.shape())));
    }
    let v: Vec<f32> = a.iter().copied().collect();
    Array2::from_shape_vec((h, w), v).map_err(|e| Error::Model(format!("{what}: {e}")))
}

/// Shape of a view (for tests and callers that build problems by hand).
pub fn image_dims(img: ArrayView3<f32>) -> (usize, usize) {
    let (_, h, w) = img.dim();
    (h, w)
}
