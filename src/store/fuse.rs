//! Fusion from a depth store: the stored views of a scene as a [`ViewSource`], checked against the
//! scene, and each view's neighbour list from the scene's view ranking.

use rayon::prelude::*;

use super::record::{sha256_file, CameraRecord, EstimateSettings, ViewOutputs};
use super::{file_stems, DepthStore};
use crate::error::{Error, Result};
use crate::fusion::streaming::ViewSource;
use crate::fusion::FusionView;
use crate::pipeline::DepthMask;
use crate::scene::{BoundingBox, Scene};

/// The views of a store that have depth maps, in scene order, loaded on demand.
#[derive(Debug)]
pub struct StoredViews<'a> {
    store: &'a DepthStore,
    /// Scene index of each stored view.
    pub scene_index: Vec<usize>,
    pub names: Vec<String>,
    pub outputs: Vec<ViewOutputs>,
    volume: Option<BoundingBox>,
    mask: DepthMask,
}

impl<'a> StoredViews<'a> {
    /// The stored views of `refs` (scene indices), each record checked against the store's
    /// `settings` and the scene (camera and image bytes). Views recorded as not estimated (no
    /// source views) are left out, as the one-shot run leaves them out.
    pub fn open(
        store: &'a DepthStore,
        settings: &EstimateSettings,
        scene: &Scene,
        refs: &[usize],
        mask: DepthMask,
    ) -> Result<Self> {
        let stems = file_stems(scene);
        let err = |msg: String| Error::Store { path: store.root.clone(), msg };
        let hashes: Vec<Result<(String, Option<String>)>> = refs
            .par_iter()
            .map(|&r| {
                let v = &scene.views[r];
                Ok((sha256_file(&v.image_path)?, v.mask.as_ref().map(|m| m.sha256()).transpose()?))
            })
            .collect();
        let mut out = Self {
            store,
            scene_index: Vec::new(),
            names: Vec::new(),
            outputs: Vec::new(),
            volume: scene.volume,
            mask,
        };
        let again = "run `cdsmvs-run estimate` on the scene and store again: it recomputes such views";
        for (&r, hash) in refs.iter().zip(hashes) {
            let view = &scene.views[r];
            let stem = &stems[r];
            let record = store.read_record(stem)?.ok_or_else(|| {
                err(format!(
                    "view {} has not been estimated ({} is missing); run `cdsmvs-run estimate` (it resumes \
                     where it stopped)",
                    view.name,
                    store.record_path(stem).display()
                ))
            })?;
            if let Some((field, was, now)) = record.settings.differences(settings).into_iter().next() {
                return Err(err(format!(
                    "view {} was estimated with {field} = {was}, the store with {now}; {again}",
                    view.name
                )));
            }
            if record.inputs.reference.camera != CameraRecord::from(&view.camera) {
                return Err(err(format!(
                    "view {}: its camera changed since it was estimated; {again}",
                    view.name
                )));
            }
            let (hash, mask_hash) = hash?;
            if record.inputs.reference.mask_sha256 != mask_hash {
                return Err(err(format!(
                    "view {}: its mask changed (or was added or removed) since it was estimated; {again}",
                    view.name
                )));
            }
            if record.inputs.reference.sha256 != hash {
                return Err(err(format!(
                    "view {}: image {} changed since it was estimated; {again}",
                    view.name,
                    view.image_path.display()
                )));
            }
            let Some(outputs) = record.outputs else { continue };
            out.scene_index.push(r);
            out.names.push(view.name.clone());
            out.outputs.push(outputs);
        }
        if out.outputs.is_empty() {
            return Err(err("no view of the store has a depth map".into()));
        }
        Ok(out)
    }

    /// Bytes of one view in memory as fusion holds it (largest view).
    pub fn largest_view_pixels(&self) -> usize {
        self.outputs.iter().map(|o| o.width * o.height).max().unwrap_or(0)
    }

    /// For each stored view, its first `k` neighbours, in stored-view numbering (`None`: all other
    /// stored views, in order): the stored views of the scene's ranking (`pair.txt` or the
    /// geometric view selection) first, best first; when the ranking lists fewer than `k`, the
    /// other stored views by the distance of their camera centres, nearest first.
    pub fn neighbours(&self, scene: &Scene, k: Option<usize>) -> Vec<Vec<usize>> {
        let n = self.scene_index.len();
        let Some(k) = k else {
            return (0..n).map(|r| (0..n).filter(|&j| j != r).collect()).collect();
        };
        let centres: Vec<nalgebra::Vector3<f64>> =
            self.outputs.iter().map(|o| o.camera.camera().center()).collect();
        let mut position = vec![usize::MAX; scene.views.len()];
        for (i, &s) in self.scene_index.iter().enumerate() {
            position[s] = i;
        }
        self.scene_index
            .iter()
            .enumerate()
            .map(|(i, &s)| {
                let mut list = Vec::new();
                for &(j, _) in scene.pairs.get(s).map(|p| p.as_slice()).unwrap_or(&[]) {
                    let p = position.get(j).copied().unwrap_or(usize::MAX);
                    if p != usize::MAX && p != i && !list.contains(&p) && list.len() < k {
                        list.push(p);
                    }
                }
                if list.len() < k {
                    let mut rest: Vec<(f64, usize)> = (0..n)
                        .filter(|j| *j != i && !list.contains(j))
                        .map(|j| ((centres[j] - centres[i]).norm(), j))
                        .collect();
                    rest.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                    list.extend(rest.into_iter().take(k - list.len()).map(|(_, j)| j));
                }
                list
            })
            .collect()
    }
}

impl StoredViews<'_> {
    /// The cameras of the stored views (at their depth maps' resolution).
    pub fn cameras(&self) -> Vec<crate::geometry::camera::Camera> {
        self.outputs.iter().map(|o| o.camera.camera()).collect()
    }

    /// The footprints of the stored views ([`crate::fusion::parts::footprint`] of each depth
    /// map as stored, hash-checked), cached in the store's `parts/footprints.json`.
    pub fn footprints(&self) -> Result<Vec<Option<crate::fusion::parts::Footprint>>> {
        // A footprint depends on the depth map and the camera.
        let keys: Vec<(String, String)> = self
            .names
            .iter()
            .zip(&self.outputs)
            .map(|(n, o)| {
                let camera = serde_json::to_string(&o.camera).unwrap_or_default();
                (n.clone(), super::record::sha256_hex(format!("{}{camera}", o.depth.sha256).as_bytes()))
            })
            .collect();
        self.store.footprints(&keys, |i| {
            let o = &self.outputs[i];
            let path = self.store.root.join("depth").join(&o.depth.file);
            let bytes = crate::limits::read_file(&path)?;
            if super::record::sha256_hex(&bytes) != o.depth.sha256 {
                return Err(Error::Store {
                    path: path.clone(),
                    msg: "differs from its record; run `cdsmvs-run estimate` again, it recomputes the view"
                        .into(),
                });
            }
            let depth = crate::io::depth_maps::parse_pfm(&bytes, &path)?;
            Ok(crate::fusion::parts::footprint(&o.camera.camera(), &depth))
        })
    }
}

impl ViewSource for StoredViews<'_> {
    fn len(&self) -> usize {
        self.outputs.len()
    }

    fn load(&self, i: usize) -> Result<FusionView> {
        let outputs = self.outputs.get(i).ok_or_else(|| Error::Fusion(format!("view {i} is not stored")))?;
        self.store.load_view(&self.names[i], outputs, self.volume.as_ref(), &self.mask)
    }
}
