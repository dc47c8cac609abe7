//! The merge's other outputs, written from the merged part points as they stream by (memory
//! independent of the cloud's size): COLMAP's visibility file (`fused.ply.vis`) and the COLMAP
//! sparse model (`--sparse-out`). They are the bytes that
//! [`crate::io::colmap_workspace::write_fused_with_visibility`] and
//! [`crate::io::colmap_sparse::write_sparse_model`] write from the whole cloud in memory (the
//! tests compare them); see those modules for the formats.
//!
//! The sparse model's `images.bin` lists each image's track pixels, image by image, while the
//! points arrive point by point: the pixels go to a spill file beside the model, which is read
//! again once per batch of images whose pixels fit the memory budget (one pass for most scenes).

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use super::parts::{PartPoint, PlySink};
use crate::error::{Error, Result};
use crate::io::atomic::{temp_path, track, untrack};
use crate::io::colmap_sparse::{ModelImages, SparseImage, SparseModel, SparseModelOptions};
use crate::io::colmap_workspace::visibility_record;
use crate::io::ply::PlyFormat;

/// A file written front to back into a temporary file beside `path`, renamed by
/// [`TempOut::finish`] (dropped unfinished, the temporary file is removed).
struct TempOut {
    path: PathBuf,
    tmp: PathBuf,
    out: Option<BufWriter<File>>,
}

impl TempOut {
    fn create(path: &Path) -> Result<Self> {
        let tmp = temp_path(path);
        track(&tmp);
        let file = File::options().read(true).write(true).create(true).truncate(true).open(&tmp);
        let file = file.map_err(|e| {
            untrack(&tmp);
            Error::io(&tmp, e)
        })?;
        Ok(Self { path: path.to_path_buf(), tmp, out: Some(BufWriter::with_capacity(1 << 20, file)) })
    }

    fn write(&mut self, bytes: &[u8]) -> Result<()> {
        let out = self.out.as_mut().ok_or_else(|| Error::io(&self.tmp, std::io::Error::other("finished")))?;
        out.write_all(bytes).map_err(|e| Error::io(&self.tmp, e))
    }

    /// The bytes written so far, from the start (for a spill file, never renamed).
    fn read_back(&mut self) -> Result<BufReader<File>> {
        let out = self.out.as_mut().ok_or_else(|| Error::io(&self.tmp, std::io::Error::other("finished")))?;
        out.flush().map_err(|e| Error::io(&self.tmp, e))?;
        let f = File::open(&self.tmp).map_err(|e| Error::io(&self.tmp, e))?;
        Ok(BufReader::with_capacity(1 << 20, f))
    }

    /// Writes `patch` at byte `at` (a count known only at the end), syncs and renames.
    fn finish(mut self, patch: Option<(u64, &[u8])>) -> Result<()> {
        let out = self.out.take().ok_or_else(|| Error::io(&self.tmp, std::io::Error::other("finished")))?;
        let io = |e| Error::io(&self.tmp, e);
        let mut f = out.into_inner().map_err(|e| Error::io(&self.tmp, e.into_error()))?;
        if let Some((at, bytes)) = patch {
            f.seek(SeekFrom::Start(at)).map_err(io)?;
            f.write_all(bytes).map_err(io)?;
        }
        f.sync_all().map_err(io)?;
        drop(f);
        std::fs::rename(&self.tmp, &self.path).map_err(|e| Error::io(&self.path, e))?;
        untrack(&self.tmp);
        Ok(())
    }
}

impl Drop for TempOut {
    fn drop(&mut self) {
        if self.out.is_some() {
            let _ = std::fs::remove_file(&self.tmp);
            untrack(&self.tmp);
        }
    }
}

/// `fused.ply.vis` of the merged cloud: per point the distinct views of its track, in track order.
pub struct VisSink {
    out: TempOut,
    count: u64,
    num_images: usize,
    seen: Vec<u32>,
    buf: Vec<u8>,
}

impl VisSink {
    pub fn create(path: &Path, num_images: usize) -> Result<Self> {
        let mut out = TempOut::create(path)?;
        out.write(&0u64.to_le_bytes())?;
        Ok(Self { out, count: 0, num_images, seen: Vec::new(), buf: Vec::new() })
    }

    pub fn push(&mut self, h: &PartPoint) -> Result<()> {
        if let Some(e) = h.track.iter().find(|e| e.view as usize >= self.num_images) {
            return Err(Error::Output {
                path: self.out.path.clone(),
                msg: format!("a track names view {} of a {}-image workspace", e.view, self.num_images),
            });
        }
        self.buf.clear();
        visibility_record(&h.track, &mut self.seen, &mut self.buf);
        self.out.write(&self.buf)?;
        self.count += 1;
        Ok(())
    }

    pub fn finish(self) -> Result<()> {
        let count = self.count.to_le_bytes();
        self.out.finish(Some((0, &count)))
    }
}

/// Bytes of one spilled track pixel: image, x, y, point id.
const SPILL: usize = 4 + 8 + 8 + 8;

/// The COLMAP sparse model of the merged cloud (`--sparse-out`), point by point.
pub struct SparseSink {
    root: PathBuf,
    model: ModelImages,
    /// Points of the cloud, points kept, points seen, points written.
    len: usize,
    keep: usize,
    seen: usize,
    written: usize,
    points3d: TempOut,
    ply: PlySink,
    spill: TempOut,
    per_image: Vec<u64>,
    next2d: Vec<u32>,
    observations: usize,
    budget: usize,
    buf: Vec<u8>,
}

impl SparseSink {
    /// A model of `images` (one per fusion view, in the views' order) in `dir`, for a cloud of
    /// `len` points, holding at most about `budget` bytes of track pixels at a time. The checks are
    /// those of [`crate::io::colmap_sparse::write_sparse_model`], in its order.
    pub fn create(
        dir: &Path,
        images: Vec<SparseImage>,
        opts: &SparseModelOptions,
        len: usize,
        budget: usize,
    ) -> Result<Self> {
        opts.validate()?;
        let root = dir.to_path_buf();
        let model = ModelImages::check(&root, images)?;
        let keep = opts.max_points.map_or(len, |m| m.min(len));
        std::fs::create_dir_all(&root).map_err(|e| Error::io(&root, e))?;
        let mut points3d = TempOut::create(&root.join("points3D.bin"))?;
        points3d.write(&(keep as u64).to_le_bytes())?;
        let ply = PlySink::create(&root.join("points3D.ply"), PlyFormat::BinaryLittleEndian)?;
        let spill = TempOut::create(&root.join("points2D.spill"))?;
        let n = model.len();
        Ok(Self {
            root,
            model,
            len,
            keep,
            seen: 0,
            written: 0,
            points3d,
            ply,
            spill,
            per_image: vec![0; n],
            next2d: vec![0; n],
            observations: 0,
            budget,
            buf: Vec::new(),
        })
    }

    /// The index of the `n`-th kept point ([`crate::io::colmap_sparse::subsample_indices`]).
    fn kept_index(&self, n: usize) -> usize {
        if self.keep < self.len {
            ((n as u128 * self.len as u128) / self.keep as u128) as usize
        } else {
            n
        }
    }

    pub fn push(&mut self, h: &PartPoint) -> Result<()> {
        let p = self.seen;
        self.seen += 1;
        if self.written >= self.keep || self.kept_index(self.written) != p {
            return Ok(());
        }
        self.model.check_track(&self.root, p, &h.track)?;
        let id = self.written as u64 + 1;
        self.written += 1;
        self.buf.clear();
        for e in &h.track {
            let (x, y) = self.model.track_px(e);
            self.buf.extend_from_slice(&e.view.to_le_bytes());
            self.buf.extend_from_slice(&x.to_le_bytes());
            self.buf.extend_from_slice(&y.to_le_bytes());
            self.buf.extend_from_slice(&id.to_le_bytes());
            self.per_image[e.view as usize] += 1;
            self.observations += 1;
        }
        self.spill.write(&self.buf)?;
        self.buf.clear();
        self.model.point_record(id, h.point, h.color, &h.track, &mut self.next2d, &mut self.buf);
        self.points3d.write(&self.buf)?;
        self.ply.push(h)
    }

    /// Writes `images.bin` and `cameras.bin` and renames the streamed files into place.
    pub fn finish(mut self) -> Result<SparseModel> {
        if self.seen != self.len || self.written != self.keep {
            return Err(Error::Output {
                path: self.root.clone(),
                msg: format!(
                    "the merge gave {} points, the part records {}; fuse the parts again",
                    self.seen, self.len
                ),
            });
        }
        self.model.write_cameras(&self.root.join("cameras.bin"))?;
        self.write_images()?;
        let Self { points3d, ply, root, model, observations, keep, len, .. } = self;
        points3d.finish(None)?;
        ply.finish()?;
        let model = SparseModel {
            root,
            num_images: model.len(),
            num_points: keep,
            num_observations: observations,
            bytes: 0,
        };
        model.counted(len)
    }

    /// `images.bin`: image after image, each with its track pixels in point order, gathered from
    /// the spill file batch by batch of images (an image alone in its batch is copied through).
    fn write_images(&mut self) -> Result<()> {
        let mut out = TempOut::create(&self.root.join("images.bin"))?;
        let n = self.model.len();
        out.write(&(n as u64).to_le_bytes())?;
        let mut a = 0;
        while a < n {
            let mut b = a + 1;
            let mut bytes = self.per_image[a] as usize * 24;
            while b < n && bytes + self.per_image[b] as usize * 24 <= self.budget {
                bytes += self.per_image[b] as usize * 24;
                b += 1;
            }
            let mut batch: Vec<Vec<u8>> = Vec::new();
            if b > a + 1 {
                for i in a..b {
                    let mut v = Vec::new();
                    v.try_reserve_exact(self.per_image[i] as usize * 24).map_err(|_| Error::Output {
                        path: self.root.clone(),
                        msg: format!("no memory for {} track pixels of images.bin", self.per_image[i]),
                    })?;
                    batch.push(v);
                }
            }
            let mut input = self.spill.read_back()?;
            let mut rec = [0u8; SPILL];
            let spill = self.spill.tmp.clone();
            let mut read = |rec: &mut [u8; SPILL]| -> Result<bool> {
                match input.read_exact(rec) {
                    Ok(()) => Ok(true),
                    Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => Ok(false),
                    Err(e) => Err(Error::io(&spill, e)),
                }
            };
            if b == a + 1 {
                self.image_header(&mut out, a)?;
                while read(&mut rec)? {
                    if u32::from_le_bytes([rec[0], rec[1], rec[2], rec[3]]) as usize == a {
                        out.write(&rec[4..])?;
                    }
                }
            } else {
                while read(&mut rec)? {
                    let j = u32::from_le_bytes([rec[0], rec[1], rec[2], rec[3]]) as usize;
                    if (a..b).contains(&j) {
                        batch[j - a].extend_from_slice(&rec[4..]);
                    }
                }
                for (i, pixels) in (a..b).zip(&batch) {
                    self.image_header(&mut out, i)?;
                    out.write(pixels)?;
                }
            }
            a = b;
        }
        out.finish(None)
    }

    /// An image's record up to its points2D count.
    fn image_header(&self, out: &mut TempOut, i: usize) -> Result<()> {
        let mut buf = Vec::with_capacity(64 + self.model.images[i].name.len());
        self.model.image_header(i, self.per_image[i], &mut buf);
        out.write(&buf)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::synthetic::dtu_like_cap;
    use crate::fusion::{fuse_with_tracks, FusedCloud, FusionMethod, GipumaOptions};
    use crate::io::colmap_sparse::write_sparse_model;
    use crate::io::colmap_workspace::write_fused_with_visibility;

    fn part_points(cloud: &FusedCloud) -> Vec<PartPoint> {
        let tracks = cloud.tracks.as_ref().unwrap();
        (0..cloud.len())
            .map(|i| PartPoint {
                point: cloud.points[i],
                normal: cloud.normals[i],
                color: cloud.colors[i],
                origin: cloud.origins[i],
                track: tracks.get(i).to_vec(),
            })
            .collect()
    }

    fn same_files(a: &Path, b: &Path, names: &[&str]) {
        for n in names {
            let (x, y) = (std::fs::read(a.join(n)).unwrap(), std::fs::read(b.join(n)).unwrap());
            assert!(x == y, "{n} differs ({} and {} bytes)", x.len(), y.len());
        }
        let left: Vec<_> = std::fs::read_dir(b).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(left.len(), names.len(), "files left beside the outputs: {left:?}");
    }

    /// The streamed visibility file and sparse model are the bytes of the in-memory writers, for
    /// any thinning and any memory budget (one image per pass, several, all).
    #[test]
    fn streamed_outputs_equal_the_in_memory_writers() {
        let views = dtu_like_cap(96, 72);
        let opts = GipumaOptions { disp_thresh: 0.5, ..Default::default() };
        let cloud = fuse_with_tracks(&views, None, &FusionMethod::Gipuma(opts)).unwrap();
        assert!(cloud.len() > 1000, "{} points", cloud.len());
        let points = part_points(&cloud);
        let images: Vec<SparseImage> = views
            .iter()
            .map(|v| {
                let (h, w) = v.depth.dim();
                SparseImage {
                    name: format!("{}.png", v.name),
                    camera: v.camera.clone(),
                    width: w as u32,
                    height: h as u32,
                    track_camera: v.camera.clone(),
                    lens: None,
                }
            })
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let (want, got) = (dir.path().join("want"), dir.path().join("got"));

        write_fused_with_visibility(&want, &cloud, views.len(), PlyFormat::BinaryLittleEndian).unwrap();
        std::fs::create_dir_all(&got).unwrap();
        let mut vis = VisSink::create(&got.join("fused.ply.vis"), views.len()).unwrap();
        let mut ply = PlySink::create(&got.join("fused.ply"), PlyFormat::BinaryLittleEndian).unwrap();
        for p in &points {
            vis.push(p).unwrap();
            ply.push(p).unwrap();
        }
        vis.finish().unwrap();
        ply.finish().unwrap();
        same_files(&want, &got, &["fused.ply", "fused.ply.vis"]);

        let files = ["cameras.bin", "images.bin", "points3D.bin", "points3D.ply"];
        for max_points in [None, Some(cloud.len() / 3), Some(1), Some(cloud.len() + 5)] {
            let sparse = SparseModelOptions { max_points };
            let (want, got) = (dir.path().join("sw"), dir.path().join("sg"));
            let _ = std::fs::remove_dir_all(&want);
            let model = write_sparse_model(&want, &images, &cloud, &sparse).unwrap();
            for budget in [1usize, 5000, 1 << 30] {
                let _ = std::fs::remove_dir_all(&got);
                let mut sink =
                    SparseSink::create(&got, images.clone(), &sparse, points.len(), budget).unwrap();
                for p in &points {
                    sink.push(p).unwrap();
                }
                let streamed = sink.finish().unwrap();
                assert_eq!(streamed, SparseModel { root: got.clone(), ..model.clone() });
                same_files(&want, &got, &files);
            }
        }

        // A cloud shorter than the records said, or a track naming no image: named errors.
        let mut sink =
            SparseSink::create(&got, images.clone(), &SparseModelOptions::default(), 3, 1).unwrap();
        sink.push(&points[0]).unwrap();
        let e = sink.finish().unwrap_err().to_string();
        assert!(e.contains("the merge gave 1 points, the part records 3"), "{e}");
        let mut vis = VisSink::create(&got.join("v.vis"), 2).unwrap();
        let far = points.iter().find(|p| p.track.iter().any(|t| t.view >= 2)).unwrap();
        let e = vis.push(far).unwrap_err().to_string();
        assert!(e.contains("of a 2-image workspace"), "{e}");
        drop(vis);
        assert!(!got.join("v.vis").exists());
    }
}
