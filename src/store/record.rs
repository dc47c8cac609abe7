//! What produced a stored depth map: the settings of the run, the inputs of the view, and the
//! files written for it, as JSON.
//!
//! A record is written last, after every file it names is on disk, and atomically; so a view
//! whose record is present and names files with the recorded hashes is complete, and a view
//! killed half-way has no record (or the previous run's, which then no longer matches).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::engine::cascade::BaseRange;
use crate::engine::{EngineOptions, Resolution};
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

/// Hex SHA-256 of a file's bytes.
pub fn sha256_file(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    Ok(sha256_hex(&bytes))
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
    /// `--conv`: `direct` or `fast` (records from before the option were direct).
    #[serde(default = "direct_conv")]
    pub conv: String,
}

fn direct_conv() -> String {
    "direct".into()
}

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
            conv: options.conv.name().into(),
        })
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
        f => format!("--{}", f.replace('_', "-")),
    }
}

fn differences<T: Serialize>(a: &T, b: &T) -> Vec<(String, String, String)> {
    let (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) =
        (serde_json::to_value(a), serde_json::to_value(b))
    else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for (k, va) in &a {
        let vb = b.get(k).cloned().unwrap_or(serde_json::Value::Null);
        if *va != vb {
            out.push((k.clone(), va.to_string(), vb.to_string()));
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
            conv: "fast".into(),
        }
    }

    #[test]
    fn differences_name_the_field() {
        let a = settings();
        assert!(a.differences(&a).is_empty());
        let b = EstimateSettings { numdepth: 96, ..settings() };
        assert_eq!(a.differences(&b), vec![("numdepth".to_string(), "192".to_string(), "96".to_string())]);
        assert_eq!(flag_of("numdepth"), "--numdepth");
        assert_eq!(flag_of("interval_scale"), "--interval-scale");
        // A store made with --conv direct is not reused by --conv fast (nor one from before the
        // option, which read as direct).
        let c = EstimateSettings { conv: "direct".into(), ..settings() };
        assert_eq!(
            a.differences(&c),
            vec![("conv".to_string(), "\"fast\"".to_string(), "\"direct\"".to_string())]
        );
        assert_eq!(flag_of("conv"), "--conv");
        let mut old = serde_json::to_value(&a).unwrap();
        old.as_object_mut().unwrap().remove("conv");
        let old: EstimateSettings = serde_json::from_value(old).unwrap();
        assert_eq!(old.conv, "direct");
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
