//! The viewer: a fused cloud, its cameras and each view's maps in the browser (`cdsmvs-run view`).
//!
//! - [`lod`]: the cloud's subsample pyramid, cached beside the PLY;
//! - [`support`]: per point the confidence of the depth maps that confirm it;
//! - [`maps`]: the views (cameras, photographs, masks, depth and confidence files);
//! - [`thumbs`]: PNG pictures of the maps, made in memory;
//! - [`site`]: what each URL path of the viewer is (shared by the server and the export);
//! - [`server`]: the HTTP server (tiny_http) over [`site`];
//! - [`export`]: the same site as a static folder;
//! - [`assets`]: the page, its script and styles, built into the binary.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use rayon::prelude::*;
use sha2::Digest;

use crate::error::Result;
use crate::io::ply::read_ply;
use crate::scene::Scene;

pub mod assets;
pub mod export;
pub mod lod;
pub mod maps;
pub mod server;
pub mod site;
pub mod support;
pub mod thumbs;

pub use maps::{DepthSource, ViewEntry};

/// How the pyramid was had.
#[derive(Debug, Clone, PartialEq)]
pub enum LodOrigin {
    /// Read from the cache beside the cloud.
    Cached(PathBuf),
    /// Built now in this many seconds; `cached` says whether it was written beside the cloud
    /// (the error why not otherwise).
    Built { seconds: f64, cached: std::result::Result<PathBuf, String> },
}

/// Everything the viewer serves: the pyramid, the views and the pictures made so far.
#[derive(Debug)]
pub struct Viewer {
    pub lod: lod::Lod,
    pub views: Vec<ViewEntry>,
    pub origin: LodOrigin,
    /// The cloud's file name (for the page's title).
    pub title: String,
    /// The scene's up direction (mean of the cameras' image-up axes; +z without cameras).
    pub up: [f32; 3],
    pictures: Mutex<HashMap<String, Arc<Vec<u8>>>>,
}

/// Pictures kept in memory before the oldest are dropped (a survey's views are many).
const PICTURES_KEPT: usize = 512;

/// Identity of the depth maps behind the confidences: their paths, sizes and modification times.
fn support_key(views: &[ViewEntry]) -> String {
    let mut h = sha2::Sha256::new();
    let mut any = false;
    for v in views {
        for p in v.depth.iter().chain(v.confidence.last()) {
            any = true;
            h.update(p.to_string_lossy().as_bytes());
            if let Ok(m) = std::fs::metadata(p) {
                h.update(m.len().to_le_bytes());
                let t = m.modified().ok().and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok());
                h.update(t.map_or(0, |d| d.as_nanos()).to_le_bytes());
            }
        }
    }
    if any {
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    } else {
        String::new()
    }
}

fn scene_up(views: &[ViewEntry]) -> [f32; 3] {
    let mut up = nalgebra::Vector3::zeros();
    for v in views {
        // Image rows grow downwards: up is minus the camera's y axis, in the world.
        up -= v.camera.rotation().row(1).transpose();
    }
    match up.try_normalize(1e-9) {
        Some(u) => [u.x as f32, u.y as f32, u.z as f32],
        None => [0.0, 0.0, 1.0],
    }
}

impl Viewer {
    /// Opens the cloud `ply` with the views of `scene` and `depth`: the pyramid from its cache
    /// beside the cloud when the cache's key matches, else built (with the confidences of the
    /// depth maps) and cached.
    pub fn open(ply: &Path, scene: Option<&Scene>, depth: &DepthSource) -> Result<Self> {
        let views = maps::view_entries(scene, depth)?;
        let key = lod::LodKey::of_file(ply, support_key(&views))?;
        let cache = lod::cache_path(ply);
        let (lod, origin) = match lod::read_cache(&cache, &key) {
            Ok(Some(l)) => (l, LodOrigin::Cached(cache)),
            other => {
                if let Err(e) = other {
                    tracing::warn!(
                        "the cloud's level-of-detail cache cannot be read ({e}); building it again"
                    );
                }
                let t = Instant::now();
                let cloud = read_ply(ply)?;
                let with_depth: Vec<&ViewEntry> = views.iter().filter(|v| v.depth.is_some()).collect();
                let (confidence, per_view) = if with_depth.is_empty() {
                    (None, Vec::new())
                } else {
                    let sv = with_depth
                        .par_iter()
                        .map(|v| {
                            Ok(support::SupportView {
                                camera: v.camera.clone(),
                                depth: v.load_depth()?.unwrap_or_default(),
                                confidence: v.load_last_confidence()?,
                            })
                        })
                        .collect::<Result<Vec<_>>>()?;
                    let (c, counts) = support::point_support(&cloud.points, &sv);
                    // Counts per view of `views` (views without depth confirm nothing).
                    let mut it = counts.into_iter();
                    let per_view =
                        views.iter().map(|v| if v.depth.is_some() { it.next().unwrap_or(0) } else { 0 });
                    (Some(c), per_view.collect())
                };
                let l = lod::build(&cloud, key, confidence.as_deref(), per_view);
                let cached = lod::write_cache(&cache, &l).map(|()| cache.clone()).map_err(|e| e.to_string());
                if let Err(e) = &cached {
                    tracing::warn!(
                        "the level-of-detail cache was not written ({e}); the next start builds it again"
                    );
                }
                (l, LodOrigin::Built { seconds: t.elapsed().as_secs_f64(), cached })
            }
        };
        let title = ply.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let up = scene_up(&views);
        Ok(Self { lod, views, origin, title, up, pictures: Mutex::new(HashMap::new()) })
    }

    /// A picture made once and kept (see [`PICTURES_KEPT`]).
    pub(crate) fn picture(&self, key: &str, make: impl FnOnce() -> Result<Vec<u8>>) -> Result<Arc<Vec<u8>>> {
        if let Some(p) = self.pictures.lock().ok().and_then(|m| m.get(key).cloned()) {
            return Ok(p);
        }
        let p = Arc::new(make()?);
        if let Ok(mut m) = self.pictures.lock() {
            if m.len() >= PICTURES_KEPT {
                m.clear();
            }
            m.insert(key.to_string(), p.clone());
        }
        Ok(p)
    }
}
