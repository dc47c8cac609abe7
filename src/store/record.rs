//! What produced a stored depth map: the settings of the run, the inputs of the view, and the
//! files written for it, as JSON.
//!
//! A record is written last, after every file it names is on disk, and atomically; so a view
//! whose record is present and names files with the recorded hashes is complete, and a view
//! killed half-way has no record (or the previous run's, which then no longer matches).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::engine::cascade::BaseRange;
use crate::engine::{BackendKind, EngineOptions, Resolution};
use crate::error::{Error, Result};
use crate::geometry::camera::{Camera, DepthRange};
use crate::scene::Scene;

/// Version of the record layout; a record of another version is stale.
pub const RECORD_FORMAT: u32 = 1;

/// Hex SHA-256 of bytes.
pub fn sha256_hex(bytes: &[u8]) -> String {
    let digest = Sha256::digest(bytes);
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// Hex SHA-256 of a file's bytes, read in blocks of 1 MiB (an image of any size is hashed in the
/// same memory; reading it whole could ask for hundreds of MiB at once).
pub fn sha256_file(path: &Path) -> Result<String> {
    use std::io::Read;
    let mut file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut hash = Sha256::new();
    let mut block = vec![0u8; 1 << 20];
    loop {
        match file.read(&mut block) {
            Ok(0) => break,
            Ok(n) => hash.update(&block[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(Error::io(path, e)),
        }
    }
    Ok(hash.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Every setting that changes an estimate, with the engine version and the models' manifest.
/// Thread counts and library paths are not among them: they do not change the result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EstimateSettings {
    pub engine_version: String,
    /// SHA-256 of the model folder's `manifest.json` (which holds the hashes of every graph).
    pub models_manifest_sha256: String,
    pub views: usize,
    pub numdepth: u32,
    pub ndepths: [usize; 3],
    pub ratios: [f32; 3],
    pub interval_scale: f64,
    /// `max-size N`, `exact WxH` or `pad` / `pad max-size N`.
    pub resolution: String,
    pub temperature: f64,
    /// Middlebury's bounding-box margin (it sets the depth ranges).
    pub bbox_margin: f64,
    /// How the numbers are computed ([`computation_of`]: precision, backend, kernels, device,
    /// warp path), one JSON field each beside the others. A field a record lacks (a store of an
    /// earlier version) does not match, unless [`LEGACY_DEFAULTS`] names the value it had.
    #[serde(flatten)]
    pub computation: BTreeMap<String, String>,
}

/// The options besides the hypotheses and sizes that change the depth maps' numbers, as the
/// record holds them. A new one is one line here (and, when stores made before it existed all had
/// one known value, one line in [`LEGACY_DEFAULTS`]). What is left out changes no number: the
/// thread count, `--lean-memory`, `--no-prefetch`, the device's index (`cuda:0` and `cuda:1`), the
/// AVX-512 and AVX2 kernels (bit-identical), the library paths. The ONNX Runtime build is known
/// only once the engine is open: [`EstimateSettings::with_onnxruntime`] adds it.
pub fn computation_of(options: &EngineOptions) -> BTreeMap<String, String> {
    let backend = crate::engine::resolved_backend(options);
    let native = backend == BackendKind::Native;
    let vector = options.cpu_level.isa().map(|isa| isa.is_vector()).unwrap_or(true);
    let device = options.device.name();
    let device = device.split(':').next().unwrap_or("cpu");
    [
        ("precision", options.precision.name().to_string()),
        ("backend", backend.name().to_string()),
        // The portable kernels differ from the vector ones by rounding.
        (
            "kernels",
            (if !native {
                "-"
            } else if vector {
                "vector"
            } else {
                "portable"
            })
            .to_string(),
        ),
        ("device", device.to_string()),
        ("warp", (if options.graph_warp() { "graph" } else { "host" }).to_string()),
        ("conv", options.conv.name().to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

/// Computation fields whose absence from a record means a known value: every store made before the
/// field existed computed it so (`conv`). Fields not listed here (precision, backend, kernels,
/// device, warp: stores before them may have used any) make a record without them a mismatch.
pub const LEGACY_DEFAULTS: &[(&str, &str)] = &[
    // Stores from before `--conv` computed every layer directly.
    ("conv", "direct"),
    // Stores from before the ONNX Runtime build was recorded: native ones did not use it; ONNX
    // ones may have used any build, and do not match.
    ("onnxruntime", "-"),
];

impl EstimateSettings {
    /// The settings of a run with `options` on the models in `models_dir`.
    pub fn new(options: &EngineOptions, models_dir: &Path, bbox_margin: f64) -> Result<Self> {
        let resolution = match options.resolution {
            Resolution::MaxSize(m) => format!("max-size {m}"),
            Resolution::Exact(w, h) => format!("exact {w}x{h}"),
            Resolution::Pad { max_size: None } => "pad".to_string(),
            Resolution::Pad { max_size: Some(m) } => format!("pad max-size {m}"),
        };
        Ok(Self {
            engine_version: env!("CARGO_PKG_VERSION").to_string(),
            models_manifest_sha256: sha256_file(&models_dir.join("manifest.json"))?,
            views: options.views,
            numdepth: options.numdepth,
            ndepths: options.ndepths,
            ratios: options.ratios,
            interval_scale: options.interval_scale,
            resolution,
            temperature: options.temperature,
            bbox_margin,
            computation: computation_of(options),
        })
    }

    /// These settings with the ONNX Runtime build that computes them (field `onnxruntime`): `build`
    /// ([`crate::engine::onnxruntime_build`], once the engine is open) for the ONNX backend, `-` for
    /// the native one, whose numbers do not depend on it.
    pub fn with_onnxruntime(mut self, build: Option<String>) -> Self {
        let onnx = self.computation.get("backend").is_some_and(|b| b == "onnx");
        let value = if onnx { build.unwrap_or_else(|| "not loaded".into()) } else { "-".into() };
        self.computation.insert("onnxruntime".into(), value);
        self
    }

    /// `(field, value here, value in other)` for every field that differs, in field order.
    pub fn differences(&self, other: &Self) -> Vec<(String, String, String)> {
        differences(self, other)
    }
}

/// The command-line flag that sets a settings field, for messages.
pub fn flag_of(field: &str) -> String {
    match field {
        "models_manifest_sha256" => "--models".into(),
        "engine_version" => "the cdsmvs-run version".into(),
        "resolution" => "--size / --max-size / --pad".into(),
        "kernels" => "--cpu-level".into(),
        "onnxruntime" => "--ort-library (the ONNX Runtime build loaded)".into(),
        "warp" => "--warp (and --device)".into(),
        "backend" => {
            "--backend (auto: native where the CPU has AVX-512 or AVX2, onnx elsewhere and on GPUs)".into()
        }
        f => format!("--{}", f.replace('_', "-")),
    }
}

fn differences<T: Serialize>(a: &T, b: &T) -> Vec<(String, String, String)> {
    let (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) =
        (serde_json::to_value(a), serde_json::to_value(b))
    else {
        return Vec::new();
    };
    // A field one side lacks (a record of an earlier version) has its legacy default, else is
    // "not recorded", which matches nothing.
    let value = |m: &serde_json::Map<String, serde_json::Value>, k: &str| {
        m.get(k).cloned().or_else(|| {
            LEGACY_DEFAULTS
                .iter()
                .find(|(f, _)| *f == k)
                .map(|(_, v)| serde_json::Value::String(v.to_string()))
        })
    };
    let show = |v: &Option<serde_json::Value>| match v {
        Some(v) => v.to_string(),
        None => "(not recorded: a store of an earlier version)".to_string(),
    };
    let mut out = Vec::new();
    let extra = b.keys().filter(|k| !a.contains_key(*k));
    for k in a.keys().chain(extra) {
        let (va, vb) = (value(&a, k), value(&b, k));
        if va.is_none() || vb.is_none() || va != vb {
            out.push((k.clone(), show(&va), show(&vb)));
        }
    }
    out
}

/// A camera as stored: row-major `K` (3x3) and world-to-camera extrinsic (4x4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraRecord {
    pub k: [f64; 9],
    pub extrinsic: [f64; 16],
}

impl From<&Camera> for CameraRecord {
    fn from(c: &Camera) -> Self {
        let mut k = [0.0; 9];
        let mut e = [0.0; 16];
        for r in 0..3 {
            for col in 0..3 {
                k[r * 3 + col] = c.k[(r, col)];
            }
        }
        for r in 0..4 {
            for col in 0..4 {
                e[r * 4 + col] = c.extrinsic[(r, col)];
            }
        }
        Self { k, extrinsic: e }
    }
}

impl CameraRecord {
    pub fn camera(&self) -> Camera {
        Camera::new(
            nalgebra::Matrix3::from_row_slice(&self.k),
            nalgebra::Matrix4::from_row_slice(&self.extrinsic),
        )
    }
}

/// One input image: its file name and the SHA-256 of its bytes, with the view's camera and range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageInput {
    pub view: String,
    pub file: String,
    pub sha256: String,
    pub camera: CameraRecord,
    /// `[min, interval, max or null, num or null]` from the cam file.
    pub depth_range: Option<(f64, f64, Option<f64>, Option<u32>)>,
    /// The lens the image was undistorted from ([`crate::scene::Undistortion::describe`]), when
    /// the view's camera distorts (absent otherwise, so records of pinhole views stay as they were).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub undistorted_from: Option<String>,
    /// SHA-256 of the reference view's mask ([`crate::scene::MaskSource::sha256`]), when it has one
    /// (sources' masks do not change the reference's depth and are not recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask_sha256: Option<String>,
}

/// Everything about one reference view that its estimate depends on besides the settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewInputs {
    pub reference: ImageInput,
    /// The source views in the order the engine uses them.
    pub sources: Vec<ImageInput>,
}

/// A stored file and the SHA-256 of its bytes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredFile {
    pub file: String,
    pub sha256: String,
}

/// What was written for a view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewOutputs {
    pub width: usize,
    pub height: usize,
    /// Camera of the depth map (at the network size).
    pub camera: CameraRecord,
    /// The base hypotheses searched: `depth_min`, `interval`, `depth_max`, `num`.
    pub range: (f64, f64, f64, u32),
    /// Refined depth (PFM).
    pub depth: StoredFile,
    /// Stage confidences at their own resolutions, coarse to fine (PFM).
    pub confidence: Vec<StoredFile>,
    /// Reference colours at the depth map's resolution (RGB PNG).
    pub colors: StoredFile,
}

impl ViewOutputs {
    pub fn base_range(&self) -> BaseRange {
        let (depth_min, interval, depth_max, num) = self.range;
        BaseRange { depth_min, interval, depth_max, num }
    }

    /// Every file of the view.
    pub fn files(&self) -> impl Iterator<Item = &StoredFile> {
        std::iter::once(&self.depth).chain(&self.confidence).chain(std::iter::once(&self.colors))
    }
}

/// The record of one view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewRecord {
    pub format: u32,
    pub settings: EstimateSettings,
    pub inputs: ViewInputs,
    /// `None` when the view was not estimated (see `skipped`).
    pub outputs: Option<ViewOutputs>,
    /// Why the view has no depth map (it has no source views), when it has none.
    pub skipped: Option<String>,
}

impl ViewRecord {
    /// Why this record does not describe a run with `settings` on `inputs`, or `None` when it does.
    pub fn mismatch(&self, settings: &EstimateSettings, inputs: &ViewInputs) -> Option<String> {
        if self.format != RECORD_FORMAT {
            return Some(format!("record format {} (this version writes {RECORD_FORMAT})", self.format));
        }
        if let Some((field, was, now)) = differences(&self.settings, settings).into_iter().next() {
            return Some(format!("{field} was {was}, now {now}"));
        }
        if self.inputs.reference != inputs.reference {
            let (a, b) = (&self.inputs.reference, &inputs.reference);
            let what = if a.sha256 != b.sha256 {
                format!("image {} changed (sha256 {} -> {})", b.file, short(&a.sha256), short(&b.sha256))
            } else if a.camera != b.camera
                || a.depth_range != b.depth_range
                || a.undistorted_from != b.undistorted_from
            {
                "its camera changed".to_string()
            } else if a.mask_sha256 != b.mask_sha256 {
                match (&a.mask_sha256, &b.mask_sha256) {
                    (None, _) => "it now has a mask".to_string(),
                    (_, None) => "it no longer has a mask".to_string(),
                    (Some(x), Some(y)) => format!("its mask changed (sha256 {} -> {})", short(x), short(y)),
                }
            } else {
                format!("its image file is now {}", b.file)
            };
            return Some(what);
        }
        if self.inputs.sources != inputs.sources {
            return Some("its source views (or their images or cameras) changed".into());
        }
        None
    }
}

fn short(h: &str) -> &str {
    &h[..h.len().min(12)]
}

/// The inputs of each view, hashing each image once.
#[derive(Debug, Default)]
pub struct InputHasher {
    hashes: HashMap<PathBuf, String>,
}

impl InputHasher {
    fn image(&mut self, scene: &Scene, i: usize, reference: bool) -> Result<ImageInput> {
        let v = &scene.views[i];
        let sha256 = match self.hashes.get(&v.image_path) {
            Some(h) => h.clone(),
            None => {
                let h = sha256_file(&v.image_path)?;
                self.hashes.insert(v.image_path.clone(), h.clone());
                h
            }
        };
        let file = v.image_path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        Ok(ImageInput {
            view: v.name.clone(),
            file,
            sha256,
            camera: CameraRecord::from(&v.camera),
            depth_range: v.depth.map(|d: DepthRange| (d.min, d.interval, d.max, d.num)),
            undistorted_from: v.undistortion.as_ref().map(|u| u.describe()),
            mask_sha256: match (&v.mask, reference) {
                (Some(m), true) => Some(m.sha256()?),
                _ => None,
            },
        })
    }

    /// The inputs of reference view `r` with `views` views per depth map (the engine's sources:
    /// the first `views - 1` of the scene's ranking).
    pub fn inputs(&mut self, scene: &Scene, r: usize, views: usize) -> Result<ViewInputs> {
        let reference = self.image(scene, r, true)?;
        let source_ids: Vec<usize> = scene
            .pairs
            .get(r)
            .map(|p| p.iter().map(|(i, _)| *i).take(views.saturating_sub(1)).collect())
            .unwrap_or_default();
        let sources = source_ids.into_iter().map(|s| self.image(scene, s, false)).collect::<Result<_>>()?;
        Ok(ViewInputs { reference, sources })
    }

    /// Forget the hash of every image (a long run re-reads images changed meanwhile).
    pub fn clear(&mut self) {
        self.hashes.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_hashed_in_blocks_is_hashed_as_its_bytes() {
        let dir = tempfile::tempdir().unwrap();
        for len in [0usize, 1, (1 << 20) - 1, 1 << 20, (5 << 19) + 7] {
            let bytes: Vec<u8> = (0..len).map(|i| (i * 31 % 251) as u8).collect();
            let path = dir.path().join(format!("f{len}"));
            std::fs::write(&path, &bytes).unwrap();
            assert_eq!(sha256_file(&path).unwrap(), sha256_hex(&bytes), "{len} bytes");
        }
        let e = sha256_file(dir.path()).unwrap_err().to_string();
        assert!(e.contains(&dir.path().display().to_string()), "{e}");
    }

    fn settings() -> EstimateSettings {
        EstimateSettings {
            engine_version: "0.1.0".into(),
            models_manifest_sha256: "ab".into(),
            views: 5,
            numdepth: 192,
            ndepths: [48, 32, 8],
            ratios: [4.0, 1.5, 0.75],
            interval_scale: 1.06,
            resolution: "max-size 1600".into(),
            temperature: 0.01,
            bbox_margin: 0.02,
            computation: computation_of(&EngineOptions::default()),
        }
    }

    #[test]
    fn every_option_that_changes_the_numbers_is_recorded() {
        let base = EngineOptions::default();
        let here = computation_of(&base);
        let onnx = EngineOptions { backend: BackendKind::Onnx, ..base.clone() };
        let bf16 = EngineOptions { precision: crate::native::Precision::Bf16, ..base.clone() };
        let portable = EngineOptions {
            backend: BackendKind::Native,
            cpu_level: crate::native::CpuLevel::Portable,
            ..base.clone()
        };
        let graph = EngineOptions {
            backend: BackendKind::Onnx,
            warp: crate::engine::WarpPath::Graph,
            ..base.clone()
        };
        let cuda = EngineOptions { device: crate::onnx::Device::Cuda(0), ..base.clone() };
        for (what, other, field) in [
            ("bf16", &bf16, "precision"),
            ("portable kernels", &portable, "kernels"),
            ("graph warp", &graph, "warp"),
            ("cuda", &cuda, "device"),
        ] {
            let diff = differences(&here, &computation_of(other));
            assert!(diff.iter().any(|(f, _, _)| f == field), "{what}: {diff:?}");
        }
        if crate::engine::resolved_backend(&base) == BackendKind::Native {
            assert!(differences(&here, &computation_of(&onnx)).iter().any(|(f, _, _)| f == "backend"));
        }
        // What changes no number is not recorded.
        let same = EngineOptions {
            threads: 1,
            lean_memory: Some(true),
            ort_library: Some("/x/libonnxruntime.so".into()),
            ..base.clone()
        };
        assert_eq!(here, computation_of(&same));
        let (c0, c1) = (
            EngineOptions { device: crate::onnx::Device::Cuda(0), ..base.clone() },
            EngineOptions { device: crate::onnx::Device::Cuda(1), ..base },
        );
        assert_eq!(computation_of(&c0), computation_of(&c1), "the device's index changes no number");
    }

    #[test]
    fn the_onnxruntime_build_and_the_model_set_are_recorded() {
        let onnx = |b: &str| {
            let mut s = settings();
            s.computation.insert("backend".into(), "onnx".into());
            s.with_onnxruntime(Some(b.into()))
        };
        let diff = onnx("commit 6af1a93").differences(&onnx("commit 0000000"));
        assert_eq!(diff.len(), 1, "{diff:?}");
        assert_eq!(diff[0].0, "onnxruntime");
        assert!(flag_of("onnxruntime").contains("--ort-library"));
        // The native backend does not use it: any build matches, and so does a record without it.
        let mut native = settings();
        native.computation.insert("backend".into(), "native".into());
        let native = native.with_onnxruntime(Some("commit 6af1a93".into()));
        assert_eq!(native.computation["onnxruntime"], "-");
        let mut old = serde_json::to_value(&native).unwrap();
        old.as_object_mut().unwrap().remove("onnxruntime");
        let old: EstimateSettings = serde_json::from_value(old).unwrap();
        assert!(old.differences(&native).is_empty());
        // An ONNX record from before the field matches no build.
        let mut old = serde_json::to_value(onnx("commit 6af1a93")).unwrap();
        old.as_object_mut().unwrap().remove("onnxruntime");
        let old: EstimateSettings = serde_json::from_value(old).unwrap();
        assert_eq!(old.differences(&onnx("commit 6af1a93")).len(), 1);
        // Model sets are told apart by their manifest, which holds every graph's SHA-256 (checked at
        // load) and a fetched set's source SHA-256: `--models NAME` and `--models DIR` alike.
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        for (d, text) in
            [(&a, r#"{"graphs": {"x": {"sha256": "1"}}}"#), (&b, r#"{"graphs": {"x": {"sha256": "2"}}}"#)]
        {
            std::fs::create_dir_all(d).unwrap();
            std::fs::write(d.join("manifest.json"), text).unwrap();
        }
        let o = EngineOptions::default();
        let diff = EstimateSettings::new(&o, &a, 0.02)
            .unwrap()
            .differences(&EstimateSettings::new(&o, &b, 0.02).unwrap());
        assert_eq!(
            diff.iter().map(|d| d.0.as_str()).collect::<Vec<_>>(),
            ["models_manifest_sha256"],
            "{diff:?}"
        );
        // `--conv` is recorded: direct and fast (Winograd) convolutions round differently.
        let direct = EngineOptions { conv: crate::native::ConvAlgorithm::Direct, ..o.clone() };
        let fast = EngineOptions { conv: crate::native::ConvAlgorithm::Fast, ..o };
        assert!(differences(&computation_of(&direct), &computation_of(&fast)).iter().any(|d| d.0 == "conv"));
    }

    #[test]
    fn a_record_without_a_computation_field_does_not_match() {
        let now = settings();
        let mut old = serde_json::to_value(&now).unwrap();
        old.as_object_mut().unwrap().remove("precision");
        let old: EstimateSettings = serde_json::from_value(old).unwrap();
        let diff = old.differences(&now);
        assert_eq!(diff.len(), 1, "{diff:?}");
        assert_eq!(diff[0].0, "precision");
        assert!(diff[0].1.contains("not recorded"), "{diff:?}");
        assert_eq!(flag_of("precision"), "--precision");
        // Flattened: the fields sit beside the others in the JSON.
        let text = serde_json::to_string(&now).unwrap();
        assert!(text.contains("\"precision\":\"fp32\""), "{text}");
    }

    #[test]
    fn differences_name_the_field() {
        let a = settings();
        assert!(a.differences(&a).is_empty());
        let b = EstimateSettings { numdepth: 96, ..settings() };
        assert_eq!(a.differences(&b), vec![("numdepth".to_string(), "192".to_string(), "96".to_string())]);
        assert_eq!(flag_of("numdepth"), "--numdepth");
        assert_eq!(flag_of("interval_scale"), "--interval-scale");
        // A store made with --conv direct is not reused by --conv fast; one from before the option
        // reads as direct.
        let mut c = settings();
        c.computation.insert("conv".into(), "direct".into());
        assert_eq!(
            a.differences(&c),
            vec![("conv".to_string(), "\"fast\"".to_string(), "\"direct\"".to_string())]
        );
        assert_eq!(flag_of("conv"), "--conv");
        let mut old = serde_json::to_value(&c).unwrap();
        old.as_object_mut().unwrap().remove("conv");
        let old: EstimateSettings = serde_json::from_value(old).unwrap();
        assert!(old.differences(&c).is_empty(), "{:?}", old.differences(&c));
        assert!(!old.differences(&a).is_empty());
    }

    #[test]
    fn records_round_trip_exactly() {
        let cam = Camera::new(
            nalgebra::Matrix3::new(2892.33, 0.0, 823.205, 0.0, 2883.18, 619.071, 0.0, 0.0, 1.0),
            nalgebra::Matrix4::new(
                0.970263, 0.00747983, 0.241939, -191.02, -0.0147429, 0.999493, 0.0282234, 3.28832, -0.241605,
                -0.030951, 0.969881, 22.5401, 0.0, 0.0, 0.0, 1.0,
            ) * (1.0 / 3.0),
        );
        let rec = CameraRecord::from(&cam);
        let text = serde_json::to_string(&rec).unwrap();
        let back: CameraRecord = serde_json::from_str(&text).unwrap();
        assert_eq!(back.camera(), cam, "f64 values survive JSON bit for bit");
    }
}
