//! The depth store: the estimates of a scene on disk, resumable and shareable.
//!
//! `cdsmvs-run estimate SCENE --work DIR` fills it, `cdsmvs-run fuse SCENE --work DIR` fuses from it.
//! Layout of `DIR`:
//!
//! - `store.json`: the [`EstimateSettings`] every view of the store was made with;
//! - `depth/STEM.pfm`, `depth/STEM_conf{1,2,3}.pfm`, `depth/STEM_colors.png`: per view, the refined
//!   depth, the stage confidences (each at its stage's resolution) and the reference colours at the
//!   depth map's resolution; `STEM` is the image's own file stem (`00000000` for `00000000.jpg`);
//! - `records/STEM.json`: the view's [`ViewRecord`]: the settings, the hashes and cameras of its
//!   images, and the hashes of its files; written last, so a view is complete exactly when its
//!   record is present and its files have the recorded hashes;
//! - `locks/STEM.lock`: per-view locks ([`lock`]) that keep processes sharing the store from
//!   estimating one view twice at once.
//!
//! Every file is written to a temporary file and renamed, so a killed run leaves whole files or
//! none. Nothing in a record depends on when or where it was made, so a store made in one run, in
//! shards on several machines, or resumed after any number of kills is the same, byte for byte.

use std::path::{Path, PathBuf};

use ndarray::{Array2, Array3};

use crate::engine::{DepthEstimate, DepthProblem};
use crate::error::{Error, Result};
use crate::fusion::FusionView;
use crate::io::depth_maps::{parse_pfm, write_atomic, write_pfm};
use crate::pipeline::{mask_depth, reference_colors, DepthMask};
use crate::scene::{BoundingBox, Scene};

pub mod estimate;
pub mod fuse;
pub mod lock;
pub mod parts;
pub mod parts_outputs;
pub mod record;
pub mod shard;

pub use estimate::{estimate_views, EstimateReport, ViewOutcome};
pub use fuse::StoredViews;
pub use record::{EstimateSettings, InputHasher, ViewInputs, ViewOutputs, ViewRecord};
pub use shard::Shard;

/// Version of the store layout (in `store.json`).
pub const STORE_FORMAT: u32 = 1;

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
struct Manifest {
    format: u32,
    settings: EstimateSettings,
}

/// The file stems the views' outputs are named by: each image's own stem, or, when two images
/// share a stem (COLMAP images in several folders), the view names.
pub fn file_stems(scene: &Scene) -> Vec<String> {
    let stems: Vec<String> = scene
        .views
        .iter()
        .map(|v| {
            v.image_path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| v.name.clone())
        })
        .collect();
    // Stems that differ only in letter case name one file on a case-insensitive file system.
    let mut sorted: Vec<String> = stems.iter().map(|s| s.to_lowercase()).collect();
    sorted.sort();
    sorted.dedup();
    if sorted.len() == stems.len() && stems.iter().all(|s| !s.is_empty() && !s.starts_with('.')) {
        stems
    } else {
        scene.views.iter().map(|v| v.name.clone()).collect()
    }
}

/// One view's outputs as [`DepthStore::write_parts`] takes them.
#[derive(Debug, Clone, Copy)]
pub struct ViewParts<'a> {
    /// Refined depth `[H, W]`.
    pub depth: &'a Array2<f32>,
    /// Camera of the depth map.
    pub camera: &'a crate::geometry::camera::Camera,
    /// The base hypotheses searched (the range-end mask of fusion uses them).
    pub range: &'a crate::engine::cascade::BaseRange,
    /// Stage confidences at their own resolutions, coarse to fine.
    pub confidences: &'a [&'a Array2<f32>],
    /// Reference colours `[H, W, 3]`.
    pub colors: &'a Array3<u8>,
}

/// What the store holds for a view, checked against what a run would make.
#[derive(Debug, Clone, PartialEq)]
pub enum ViewStatus {
    /// The record matches and every file has its recorded hash.
    Current(Box<ViewRecord>),
    /// No record: never estimated, or killed before its record was written.
    Missing,
    /// A record that no longer fits (the reason says why).
    Stale(String),
}

/// A depth store folder (see the module documentation).
#[derive(Debug, Clone)]
pub struct DepthStore {
    pub root: PathBuf,
}

impl DepthStore {
    fn err(&self, msg: impl Into<String>) -> Error {
        Error::Store { path: self.root.clone(), msg: msg.into() }
    }

    fn manifest_path(&self) -> PathBuf {
        self.root.join("store.json")
    }
    pub fn record_path(&self, stem: &str) -> PathBuf {
        self.root.join("records").join(format!("{stem}.json"))
    }
    pub fn depth_path(&self, stem: &str) -> PathBuf {
        self.root.join("depth").join(format!("{stem}.pfm"))
    }
    pub fn confidence_path(&self, stem: &str, stage: usize) -> PathBuf {
        self.root.join("depth").join(format!("{stem}_conf{}.pfm", stage + 1))
    }
    pub fn colors_path(&self, stem: &str) -> PathBuf {
        self.root.join("depth").join(format!("{stem}_colors.png"))
    }
    pub fn lock_path(&self, stem: &str) -> PathBuf {
        self.root.join("locks").join(format!("{stem}.lock"))
    }

    /// Open the store at `root` for estimating with `settings`, creating it when absent. A store
    /// made with other settings is an error naming the first field that differs, unless `restart`:
    /// then the store takes the new settings and every view is recomputed as its turn comes.
    pub fn create(root: impl AsRef<Path>, settings: &EstimateSettings, restart: bool) -> Result<Self> {
        let store = Self { root: root.as_ref().to_path_buf() };
        for sub in ["depth", "records", "locks"] {
            let d = store.root.join(sub);
            std::fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
        }
        // One writer of store.json at a time.
        let _guard = lock::lock(&store.root.join("locks").join("store.json.lock"))?;
        // A writer killed while writing store.json leaves its temporary file.
        if let Ok(dir) = std::fs::read_dir(&store.root) {
            for e in dir.flatten() {
                if e.file_name().to_string_lossy().starts_with(".store.json.tmp") {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
        let want = Manifest { format: STORE_FORMAT, settings: settings.clone() };
        let have = match store.read_manifest() {
            // An unreadable store.json is rewritten with --restart: the records and depth maps stay,
            // and each view whose record still matches is skipped.
            Err(Error::Store { .. }) if restart => {
                tracing::warn!(
                    "{}: not valid; rewriting it with this run's settings",
                    store.manifest_path().display()
                );
                None
            }
            other => other?,
        };
        match have {
            Some(have) if have == want => {}
            Some(have) if !restart => {
                let (field, was, now) = if have.format != STORE_FORMAT {
                    ("format".to_string(), have.format.to_string(), STORE_FORMAT.to_string())
                } else {
                    have.settings.differences(settings).into_iter().next().unwrap_or_default()
                };
                return Err(store.err(format!(
                    "it was made with {field} = {was}, this run has {now} (set by {}); run with the store's \
                     settings, give another --work folder, or add --restart to recompute every view with \
                     this run's settings",
                    record::flag_of(&field)
                )));
            }
            _ => {
                let text = serde_json::to_string_pretty(&want).map_err(|e| store.err(e.to_string()))?;
                let path = store.manifest_path();
                write_atomic(&path, |w| {
                    use std::io::Write;
                    w.write_all(text.as_bytes()).map_err(|e| Error::io(&path, e))
                })?;
            }
        }
        Ok(store)
    }

    /// Open an existing store for reading; returns it with its settings.
    pub fn open(root: impl AsRef<Path>) -> Result<(Self, EstimateSettings)> {
        let store = Self { root: root.as_ref().to_path_buf() };
        match store.read_manifest()? {
            Some(m) if m.format == STORE_FORMAT => Ok((store, m.settings)),
            Some(m) => Err(store.err(format!(
                "store format {} (this version reads {STORE_FORMAT}); estimate into a new --work folder",
                m.format
            ))),
            None => Err(store.err(
                "not a depth store (no store.json); make one with `cdsmvs-run estimate SCENE --work DIR`",
            )),
        }
    }

    /// The store's own files and folders (`store.json`, `depth/`, `records/`, `locks/`): inputs
    /// that no output of a run may be or lie in ([`crate::io::outputs::check_not_input`]).
    /// Every file the store holds for view `stem`: its record, depth map, confidences, colours
    /// and lock. Two views whose lists share a file (stems `a` and `a_conf1`) would replace each
    /// other's files: [`crate::io::outputs::check_outputs`] refuses such a store's list.
    pub fn view_files(&self, stem: &str) -> Vec<PathBuf> {
        let mut v =
            vec![self.record_path(stem), self.depth_path(stem), self.colors_path(stem), self.lock_path(stem)];
        v.extend((0..3).map(|s| self.confidence_path(stem, s)));
        v
    }

    pub fn own_files(&self) -> Vec<PathBuf> {
        vec![
            self.manifest_path(),
            self.root.join("depth"),
            self.root.join("records"),
            self.root.join("locks"),
        ]
    }

    /// Checks that `store.json` still holds `settings`: a concurrent run with `--restart` may have
    /// switched the store to other settings, after which this run's views would be stale.
    pub fn check_settings(&self, settings: &EstimateSettings) -> Result<()> {
        let changed = |what: String| {
            self.err(format!(
                "its settings changed while this run was estimating ({what}; another run with --restart?): the \
                 views this run writes would not match the store; run `cdsmvs-run estimate` again with the store's \
                 settings, or with --restart to switch it back"
            ))
        };
        match self.read_manifest()? {
            None => Err(changed("store.json was removed".into())),
            Some(m) if m.format != STORE_FORMAT => Err(changed(format!("format is now {}", m.format))),
            Some(m) => match m.settings.differences(settings).into_iter().next() {
                Some((field, now, ours)) => Err(changed(format!(
                    "store.json now has {field} = {now}, this run {ours} (set by {})",
                    record::flag_of(&field)
                ))),
                None => Ok(()),
            },
        }
    }

    fn read_manifest(&self) -> Result<Option<Manifest>> {
        let path = self.manifest_path();
        match std::fs::read(&path) {
            Ok(bytes) => serde_json::from_slice(&bytes)
                .map(Some)
                .map_err(|e| {
                    self.err(format!(
                        "{} is not valid ({e}); add --restart to `cdsmvs-run estimate`: it writes a new one and keeps \
                         the depth maps, skipping every view whose record still matches",
                        path.display()
                    ))
                }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(Error::io(&path, e)),
        }
    }

    /// The view's record; `Ok(None)` when it has none, an error naming the file when it does not
    /// parse.
    pub fn read_record(&self, stem: &str) -> Result<Option<ViewRecord>> {
        let path = self.record_path(stem);
        match std::fs::read(&path) {
            Ok(bytes) => serde_json::from_slice(&bytes).map(Some).map_err(|e| {
                self.err(format!(
                    "{} is corrupt ({e}); run `cdsmvs-run estimate` again, it recomputes the view",
                    path.display()
                ))
            }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(Error::io(&path, e)),
        }
    }

    /// Check the files of `outputs` against their recorded hashes; the error names the first file
    /// that is missing or differs.
    pub fn verify_files(&self, outputs: &ViewOutputs) -> Result<()> {
        for f in outputs.files() {
            let path = self.root.join("depth").join(&f.file);
            let bytes = crate::limits::read_file(&path).map_err(|e| match e {
                Error::Io { error, .. } => self.err(format!(
                    "{} is missing or unreadable ({error}); run `cdsmvs-run estimate` again, it recomputes the view",
                    path.display()
                )),
                e => e,
            })?;
            self.check_hash(&path, &bytes, &f.sha256)?;
        }
        Ok(())
    }

    fn check_hash(&self, path: &Path, bytes: &[u8], want: &str) -> Result<()> {
        if record::sha256_hex(bytes) != want {
            return Err(self.err(format!(
                "{} is corrupt (its sha256 differs from its record); run `cdsmvs-run estimate` again, it \
                 recomputes the view",
                path.display()
            )));
        }
        Ok(())
    }

    /// What the store holds for view `stem` compared with a run with `settings` on `inputs`.
    pub fn status(&self, stem: &str, settings: &EstimateSettings, inputs: &ViewInputs) -> ViewStatus {
        let record = match self.read_record(stem) {
            Ok(Some(r)) => r,
            Ok(None) => return ViewStatus::Missing,
            Err(e) => return ViewStatus::Stale(e.to_string()),
        };
        if let Some(why) = record.mismatch(settings, inputs) {
            return ViewStatus::Stale(why);
        }
        if let Some(out) = &record.outputs {
            if let Err(e) = self.verify_files(out) {
                return ViewStatus::Stale(e.to_string());
            }
        }
        ViewStatus::Current(Box::new(record))
    }

    /// Remove what a killed writer of view `stem` left behind (temporary files). Call with the
    /// view's lock held.
    pub fn clean_temporaries(&self, stem: &str) {
        for sub in ["depth", "records"] {
            let Ok(dir) = std::fs::read_dir(self.root.join(sub)) else { continue };
            for e in dir.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                let ours = [format!(".{stem}."), format!(".{stem}_conf"), format!(".{stem}_colors.")];
                if name.contains(".tmp") && ours.iter().any(|p| name.starts_with(p.as_str())) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }

    /// Write a view's record (atomically). Call with the view's lock held, after its files.
    pub fn write_record(&self, stem: &str, record: &ViewRecord) -> Result<()> {
        let text = serde_json::to_string_pretty(record).map_err(|e| self.err(e.to_string()))?;
        let path = self.record_path(stem);
        write_atomic(&path, |w| {
            use std::io::Write;
            w.write_all(text.as_bytes()).map_err(|e| Error::io(&path, e))
        })
    }

    /// Write the files of one estimate, then its record. Call with the view's lock held.
    pub fn write_view(
        &self,
        stem: &str,
        settings: &EstimateSettings,
        inputs: &ViewInputs,
        problem: &DepthProblem,
        est: &DepthEstimate,
    ) -> Result<ViewRecord> {
        let (h, w) = est.depth.dim();
        let confidences: Vec<&Array2<f32>> = est.stages.iter().map(|s| &s.confidence).collect();
        let parts = ViewParts {
            depth: &est.depth,
            camera: &est.camera,
            range: &est.range,
            confidences: &confidences,
            colors: &reference_colors(problem, h, w)?,
        };
        self.write_parts(stem, settings, inputs, &parts)
    }

    /// [`DepthStore::write_view`] from the parts of an estimate (synthetic stores, other
    /// estimators). Call with the view's lock held.
    pub fn write_parts(
        &self,
        stem: &str,
        settings: &EstimateSettings,
        inputs: &ViewInputs,
        parts: &ViewParts<'_>,
    ) -> Result<ViewRecord> {
        let (h, w) = parts.depth.dim();
        if parts.colors.dim() != (h, w, 3) {
            return Err(Error::Shape(format!("colours {:?} for a {w}x{h} depth map", parts.colors.dim())));
        }
        let stored = |path: PathBuf| -> Result<record::StoredFile> {
            let sha256 = record::sha256_file(&path)?;
            let file = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            Ok(record::StoredFile { file, sha256 })
        };
        let depth = self.depth_path(stem);
        write_pfm(&depth, parts.depth.view())?;
        let mut confidence = Vec::new();
        for (s, c) in parts.confidences.iter().enumerate() {
            let p = self.confidence_path(stem, s);
            write_pfm(&p, c.view())?;
            confidence.push(stored(p)?);
        }
        let colors_path = self.colors_path(stem);
        write_colors_png(&colors_path, parts.colors)?;
        let r = parts.range;
        let outputs = ViewOutputs {
            width: w,
            height: h,
            camera: parts.camera.into(),
            range: (r.depth_min, r.interval, r.depth_max, r.num),
            depth: stored(depth)?,
            confidence,
            colors: stored(colors_path)?,
        };
        let record = ViewRecord {
            format: record::RECORD_FORMAT,
            settings: settings.clone(),
            inputs: inputs.clone(),
            outputs: Some(outputs),
            skipped: None,
        };
        self.write_record(stem, &record)?;
        Ok(record)
    }

    /// Record that a view was not estimated, and why (it has no source views).
    pub fn write_skipped(
        &self,
        stem: &str,
        settings: &EstimateSettings,
        inputs: &ViewInputs,
        why: &str,
    ) -> Result<()> {
        let record = ViewRecord {
            format: record::RECORD_FORMAT,
            settings: settings.clone(),
            inputs: inputs.clone(),
            outputs: None,
            skipped: Some(why.to_string()),
        };
        self.write_record(stem, &record)
    }

    /// The fusion input of a stored view, as [`crate::pipeline::fusion_view_masked`] makes it from
    /// the estimate (the same values, bit for bit), every file checked against its hash.
    pub fn load_view(
        &self,
        name: &str,
        outputs: &ViewOutputs,
        volume: Option<&BoundingBox>,
        mask: &DepthMask,
    ) -> Result<FusionView> {
        let read = |f: &record::StoredFile| -> Result<(PathBuf, Vec<u8>)> {
            let path = self.root.join("depth").join(&f.file);
            let bytes = crate::limits::read_file(&path).map_err(|e| match e {
                Error::Io { error, .. } => self.err(format!(
                    "{} is missing or unreadable ({error}); run `cdsmvs-run estimate` again, it recomputes the view",
                    path.display()
                )),
                e => e,
            })?;
            self.check_hash(&path, &bytes, &f.sha256)?;
            Ok((path, bytes))
        };
        let (h, w) = (outputs.height, outputs.width);
        let (path, bytes) = read(&outputs.depth)?;
        let mut depth = parse_pfm(&bytes, &path)?;
        if depth.dim() != (h, w) {
            return Err(self.err(format!("{}: {:?}, its record says {h}x{w}", path.display(), depth.dim())));
        }
        let camera = outputs.camera.camera();
        mask_depth(&mut depth, &camera, &outputs.base_range(), volume, mask);
        let mut confidence = Vec::new();
        for f in &outputs.confidence {
            let (path, bytes) = read(f)?;
            let c = parse_pfm(&bytes, &path)?;
            if c.is_empty() {
                return Err(self.err(format!("{}: empty confidence map", path.display())));
            }
            confidence.push(upsample_nearest(&c, h, w, &path)?);
        }
        let (path, bytes) = read(&outputs.colors)?;
        let colors = decode_colors_png(&path, &bytes, h, w)?;
        Ok(FusionView { camera, depth, confidence, colors, normals: None, name: name.to_string() })
    }
}

/// `c` resized (nearest) to `[h, w]`, as [`DepthEstimate::confidence_full`] does.
fn upsample_nearest(c: &Array2<f32>, h: usize, w: usize, path: &Path) -> Result<Array2<f32>> {
    let (ch, cw) = c.dim();
    // Row by row, each column's source computed once (the same values, without two divisions a
    // pixel: this ran for every pixel of every stage of every view fusion loads).
    let cols: Vec<usize> = (0..w).map(|x| (x * cw / w).min(cw - 1)).collect();
    let mut out = crate::limits::try_array(ndarray::Ix2(h, w), 0.0f32, || {
        format!("{} resized to {w}x{h}", path.display())
    })?;
    for (y, mut row) in out.rows_mut().into_iter().enumerate() {
        let src = c.row((y * ch / h).min(ch - 1));
        for (o, &x) in row.iter_mut().zip(&cols) {
            *o = src[x];
        }
    }
    Ok(out)
}

fn write_colors_png(path: &Path, colors: &Array3<u8>) -> Result<()> {
    use image::ImageEncoder;
    let (h, w, _) = colors.dim();
    let mut bytes = crate::limits::try_with_capacity(colors.len(), || {
        format!("writing {}: its {w}x{h} colours", path.display())
    })?;
    bytes.extend(colors.iter().copied());
    let (w32, h32) = (w as u32, h as u32);
    write_atomic(path, |f| {
        image::codecs::png::PngEncoder::new(f)
            .write_image(&bytes, w32, h32, image::ExtendedColorType::Rgb8)
            .map_err(|e| Error::Output { path: path.to_path_buf(), msg: e.to_string() })
    })
}

fn decode_colors_png(path: &Path, bytes: &[u8], h: usize, w: usize) -> Result<Array3<u8>> {
    // The decoder's pixels and the RGB copy, asked of the system first (the decoder allocates
    // as Rust does, which aborts when refused).
    crate::io::images::reserve_for(path, (h as u64).saturating_mul(w as u64).saturating_mul(6))?;
    let img = image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
        .map_err(|e| Error::Image { path: path.to_path_buf(), msg: e.to_string() })?
        .to_rgb8();
    if (img.height() as usize, img.width() as usize) != (h, w) {
        return Err(Error::Image {
            path: path.to_path_buf(),
            msg: format!("{}x{} colours for a {w}x{h} depth map", img.width(), img.height()),
        });
    }
    Array3::from_shape_vec((h, w, 3), img.into_raw()).map_err(|e| Error::Shape(e.to_string()))
}
