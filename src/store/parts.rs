//! A cloud fused in parts over a depth store: the views' footprints (cached in the store), the part
//! files and their records, and the merge of the parts into one PLY.
//!
//! Layout, under the store's `parts/` folder:
//!
//! - `footprints.json`: per view (by name) the SHA-256 of its depth file and its
//!   [`Footprint`]; views whose depth changed are measured again.
//! - `part-K-of-N.json`: the [`PartRecord`] of part `K` of `N`, written after its file: the key of
//!   what made it (settings, views, neighbour lists, plan), the file's path, SHA-256 and count.
//!
//! A part file is a binary little-endian PLY of the fused cloud's vertex records plus each point's
//! origin (`uint view`, `uint x`, `uint y`), the order key of the merge.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::record::sha256_hex;
use super::DepthStore;
use crate::error::{Error, Result};
use crate::fusion::parts::{Footprint, PartPlan};
use crate::fusion::PointOrigin;
use crate::io::atomic::{temp_path, track, untrack};
use crate::io::ply::PlyFormat;
use crate::io::ply_stream::PlyStream;

/// Version of the part files and records.
pub const PART_FORMAT: u32 = 1;

/// The cached footprints (see the module documentation).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct FootprintCache {
    format: u32,
    views: BTreeMap<String, (String, Option<Footprint>)>,
}

impl DepthStore {
    pub fn parts_dir(&self) -> PathBuf {
        self.root.join("parts")
    }

    pub fn part_record_path(&self, index: usize, count: usize) -> PathBuf {
        self.parts_dir().join(format!("part-{index}-of-{count}.json"))
    }

    /// The footprints of `views` (name and a hash of what the footprint depends on, each), measured by `measure(i)` for those
    /// not in `parts/footprints.json` with the same depth hash; the cache is then updated, under
    /// a lock, so parts started together measure each view once.
    pub fn footprints(
        &self,
        views: &[(String, String)],
        measure: impl Fn(usize) -> Result<Option<Footprint>> + Sync,
    ) -> Result<Vec<Option<Footprint>>> {
        use rayon::prelude::*;
        let dir = self.parts_dir();
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        let _guard = super::lock::lock(&self.root.join("locks").join("footprints.lock"))?;
        let path = dir.join("footprints.json");
        let mut cache: FootprintCache = match std::fs::read(&path) {
            Ok(b) => serde_json::from_slice(&b).unwrap_or_default(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => FootprintCache::default(),
            Err(e) => return Err(Error::io(&path, e)),
        };
        if cache.format != PART_FORMAT {
            cache = FootprintCache { format: PART_FORMAT, views: BTreeMap::new() };
        }
        let missing: Vec<usize> = (0..views.len())
            .filter(|&i| cache.views.get(&views[i].0).is_none_or(|(sha, _)| *sha != views[i].1))
            .collect();
        if !missing.is_empty() {
            tracing::info!(views = missing.len(), "measuring the footprints of the views");
            let measured: Vec<Result<(usize, Option<Footprint>)>> =
                missing.par_iter().map(|&i| Ok((i, measure(i)?))).collect();
            for m in measured {
                let (i, f) = m?;
                cache.views.insert(views[i].0.clone(), (views[i].1.clone(), f));
            }
            let text = serde_json::to_vec(&cache).map_err(|e| self.part_err(e.to_string()))?;
            crate::io::atomic::write_bytes_atomic(&path, &text)?;
        }
        Ok(views.iter().map(|(name, _)| cache.views.get(name).and_then(|(_, f)| f.clone())).collect())
    }

    fn part_err(&self, msg: String) -> Error {
        Error::Store { path: self.parts_dir(), msg }
    }

    /// The record of part `index` of `count`, `None` when there is none (or it does not parse:
    /// the part is made again).
    pub fn read_part_record(&self, index: usize, count: usize) -> Option<PartRecord> {
        let bytes = std::fs::read(self.part_record_path(index, count)).ok()?;
        serde_json::from_slice(&bytes).ok()
    }

    pub fn write_part_record(&self, record: &PartRecord) -> Result<()> {
        let text = serde_json::to_vec_pretty(record).map_err(|e| self.part_err(e.to_string()))?;
        crate::io::atomic::write_bytes_atomic(&self.part_record_path(record.index, record.count), &text)
    }

    /// Whether part `index` of `count` is done for `key`: its record has the key and its file
    /// the recorded hash. `Err` says why not (for the merge's errors and the part's log).
    pub fn part_status(
        &self,
        index: usize,
        count: usize,
        key: &str,
    ) -> std::result::Result<PartRecord, String> {
        let path = self.part_record_path(index, count);
        let Some(rec) = self.read_part_record(index, count) else {
            return Err(format!(
                "part {index}/{count} has not been fused ({} is missing or unreadable)",
                path.display()
            ));
        };
        if rec.format != PART_FORMAT || rec.key != key {
            return Err(format!(
                "part {index}/{count} is stale: it was fused from other views, depth maps or fusion settings \
                 ({})",
                path.display()
            ));
        }
        match sha256_of_file(Path::new(&rec.file)) {
            Ok(sha) if sha == rec.sha256 => Ok(rec),
            Ok(_) => Err(format!(
                "part {index}/{count}: {} differs from its record (changed since it was fused)",
                rec.file
            )),
            Err(e) => Err(format!("part {index}/{count}: {} is missing or unreadable ({e})", rec.file)),
        }
    }
}

/// The key of a part: SHA-256 of everything its points depend on.
pub fn part_key(what: &impl Serialize) -> Result<String> {
    let text = serde_json::to_vec(what).map_err(|e| Error::Fusion(format!("part key: {e}")))?;
    Ok(sha256_hex(&text))
}

/// What a finished part is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PartRecord {
    pub format: u32,
    pub index: usize,
    pub count: usize,
    pub key: String,
    pub plan: PartPlan,
    /// The part file (absolute path).
    pub file: String,
    pub sha256: String,
    pub points: usize,
    /// The margin that made the part exact, and the attempts it took.
    pub margin: f64,
    pub attempts: usize,
    /// Views read as reference views.
    pub reference_views: usize,
}

/// Hex SHA-256 of a file, read in pieces.
pub fn sha256_of_file(path: &Path) -> std::io::Result<String> {
    let mut f = File::open(path)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

const RECORD: usize = 27 + 12;
const COUNT_DIGITS: usize = 20;

fn part_header(count: usize) -> String {
    format!(
        "ply\nformat binary_little_endian 1.0\ncomment cdsmvs part {PART_FORMAT}\nelement vertex {count:0COUNT_DIGITS$}\n\
         property float x\nproperty float y\nproperty float z\n\
         property float nx\nproperty float ny\nproperty float nz\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\n\
         property uint view\nproperty uint px\nproperty uint py\nend_header\n"
    )
}

/// A part file being written (to a temporary file, renamed by [`PartWriter::finish`]; dropped
/// unfinished, the temporary file is removed).
pub struct PartWriter {
    path: PathBuf,
    tmp: PathBuf,
    out: Option<BufWriter<File>>,
    count: usize,
}

impl PartWriter {
    pub fn create(path: &Path) -> Result<Self> {
        let tmp = temp_path(path);
        track(&tmp);
        let mut out = BufWriter::with_capacity(1 << 20, File::create(&tmp).map_err(|e| Error::io(&tmp, e))?);
        out.write_all(part_header(0).as_bytes()).map_err(|e| Error::io(&tmp, e))?;
        Ok(Self { path: path.to_path_buf(), tmp, out: Some(out), count: 0 })
    }

    /// Forget every point written (a part starting again).
    pub fn clear(&mut self) -> Result<()> {
        let out = self.out.as_mut().ok_or_else(|| Error::io(&self.tmp, std::io::Error::other("finished")))?;
        out.flush().map_err(|e| Error::io(&self.tmp, e))?;
        let f = out.get_mut();
        f.set_len(part_header(0).len() as u64).map_err(|e| Error::io(&self.tmp, e))?;
        f.seek(SeekFrom::End(0)).map_err(|e| Error::io(&self.tmp, e))?;
        self.count = 0;
        Ok(())
    }

    pub fn write(&mut self, p: &crate::fusion::streaming::PointsOut<'_>) -> Result<()> {
        let out = self.out.as_mut().ok_or_else(|| Error::io(&self.tmp, std::io::Error::other("finished")))?;
        let mut rec = [0u8; RECORD];
        for i in 0..p.points.len() {
            for (k, v) in p.points[i].iter().chain(&p.normals[i]).enumerate() {
                rec[k * 4..k * 4 + 4].copy_from_slice(&v.to_le_bytes());
            }
            rec[24..27].copy_from_slice(&p.colors[i]);
            let o = &p.origins[i];
            rec[27..31].copy_from_slice(&o.view.to_le_bytes());
            rec[31..35].copy_from_slice(&o.x.to_le_bytes());
            rec[35..39].copy_from_slice(&o.y.to_le_bytes());
            out.write_all(&rec).map_err(|e| Error::io(&self.tmp, e))?;
        }
        self.count += p.points.len();
        Ok(())
    }

    /// Writes the count into the header, syncs and renames; returns the count.
    pub fn finish(mut self) -> Result<usize> {
        let mut out =
            self.out.take().ok_or_else(|| Error::io(&self.tmp, std::io::Error::other("finished")))?;
        let io = |e| Error::io(&self.tmp, e);
        out.flush().map_err(io)?;
        let mut f = out.into_inner().map_err(|e| Error::io(&self.tmp, e.into_error()))?;
        f.seek(SeekFrom::Start(0)).map_err(io)?;
        f.write_all(part_header(self.count).as_bytes()).map_err(io)?;
        f.sync_all().map_err(io)?;
        drop(f);
        std::fs::rename(&self.tmp, &self.path).map_err(|e| Error::io(&self.path, e))?;
        untrack(&self.tmp);
        Ok(self.count)
    }
}

impl Drop for PartWriter {
    fn drop(&mut self) {
        if self.out.is_some() {
            let _ = std::fs::remove_file(&self.tmp);
            untrack(&self.tmp);
        }
    }
}

/// One point of a part file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PartPoint {
    pub point: [f32; 3],
    pub normal: [f32; 3],
    pub color: [u8; 3],
    pub origin: PointOrigin,
}

impl PartPoint {
    /// The fusion order: reference view, tile row, tile column, pixel row, pixel column.
    pub fn order(&self) -> (u32, u32, u32, u32, u32) {
        let o = &self.origin;
        let (tw, th) = (crate::fusion::TILE_W as u32, crate::fusion::TILE_H as u32);
        (o.view, o.y / th, o.x / tw, o.y, o.x)
    }
}

/// A part file read point by point.
pub struct PartReader {
    path: PathBuf,
    input: BufReader<File>,
    left: usize,
}

impl PartReader {
    pub fn open(path: &Path) -> Result<Self> {
        let bad = |msg: &str| Error::Output {
            path: path.to_path_buf(),
            msg: format!("not a cdsmvs part file: {msg}"),
        };
        let mut input = BufReader::with_capacity(1 << 20, File::open(path).map_err(|e| Error::io(path, e))?);
        let mut header = String::new();
        while !header.ends_with("end_header\n") {
            if input.read_line(&mut header).map_err(|e| Error::io(path, e))? == 0 || header.len() > 4096 {
                return Err(bad("no end_header"));
            }
        }
        let count = header
            .lines()
            .find_map(|l| l.strip_prefix("element vertex "))
            .and_then(|c| c.trim().parse::<usize>().ok())
            .ok_or_else(|| bad("no vertex count"))?;
        if header != part_header(count) {
            return Err(bad("another header"));
        }
        Ok(Self { path: path.to_path_buf(), input, left: count })
    }

    pub fn next_point(&mut self) -> Result<Option<PartPoint>> {
        if self.left == 0 {
            return Ok(None);
        }
        let mut rec = [0u8; RECORD];
        self.input.read_exact(&mut rec).map_err(|e| Error::io(&self.path, e))?;
        self.left -= 1;
        let f = |k: usize| f32::from_le_bytes([rec[k * 4], rec[k * 4 + 1], rec[k * 4 + 2], rec[k * 4 + 3]]);
        let u = |at: usize| u32::from_le_bytes([rec[at], rec[at + 1], rec[at + 2], rec[at + 3]]);
        Ok(Some(PartPoint {
            point: [f(0), f(1), f(2)],
            normal: [f(3), f(4), f(5)],
            color: [rec[24], rec[25], rec[26]],
            origin: PointOrigin { view: u(27), x: u(31), y: u(35), num_consistent: 0 },
        }))
    }
}

/// Merges part files into one PLY at `out` in the fusion order (each part is in that order), in
/// memory independent of the cloud's size; returns the number of points. A point twice (the same
/// origin in two parts) is an error.
pub fn merge_parts(files: &[PathBuf], out: &Path, format: PlyFormat) -> Result<usize> {
    let mut readers = files.iter().map(|f| PartReader::open(f)).collect::<Result<Vec<_>>>()?;
    let mut heads: Vec<Option<PartPoint>> =
        readers.iter_mut().map(|r| r.next_point()).collect::<Result<_>>()?;
    let mut ply = PlyStream::create(out, format)?;
    let (mut p, mut n, mut c) = (Vec::new(), Vec::new(), Vec::new());
    let mut last: Option<(u32, u32, u32, u32, u32)> = None;
    loop {
        let best = heads.iter().enumerate().filter_map(|(i, h)| h.as_ref().map(|h| (h.order(), i))).min();
        let Some((key, i)) = best else { break };
        if last.is_some_and(|l| l >= key) {
            return Err(Error::Output {
                path: files[i].clone(),
                msg: format!(
                    "point of view {} pixel ({}, {}) is in two parts, or a part is out of order; fuse the parts again",
                    key.0, key.4, key.3
                ),
            });
        }
        last = Some(key);
        if let Some(h) = heads[i].take() {
            p.push(h.point);
            n.push(h.normal);
            c.push(h.color);
        }
        heads[i] = readers[i].next_point()?;
        if p.len() >= 1 << 16 {
            ply.write(&p, &n, &c)?;
            p.clear();
            n.clear();
            c.clear();
        }
    }
    ply.write(&p, &n, &c)?;
    ply.finish()
}
