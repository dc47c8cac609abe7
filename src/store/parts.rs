//! A cloud fused in parts over a depth store: the views' footprints (cached in the store), the part
//! files and their records, and the merge of the parts into one PLY.
//!
//! Layout, under the store's `parts/` folder:
//!
//! - `footprints.json`: per view (by name) the SHA-256 of its depth file and its
//!   [`Footprint`]; views whose depth changed are measured again.
//! - `part-K-of-N.json`: the [`PartRecord`] of part `K` of `N`, written after its file: the key of
//!   what made it (settings, views, neighbour lists, plan), the file's path (relative to the store
//!   when inside it), SHA-256 and count.
//!
//! A part file (format [`PART_FORMAT`]) is a binary little-endian PLY of the fused cloud's vertex
//! records plus each point's origin (`uint view`, `uint px`, `uint py`: the order key of the merge)
//! and its track (`list uint uint track`: `3 n` values, view, x, y of each of the `n` pixels that
//! made the point, as [`crate::fusion::Tracks`]), so the merge can write the visibility file and
//! the sparse model.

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
use crate::fusion::{PointOrigin, TrackElement};
use crate::io::atomic::{temp_path, track, untrack};
use crate::io::ply::PlyFormat;
use crate::io::ply_stream::PlyStream;

/// Version of the part files and records: 2 keeps each point's track (1 did not).
pub const PART_FORMAT: u32 = 2;
/// Version of `footprints.json`.
const FOOTPRINT_FORMAT: u32 = 1;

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
        if cache.format != FOOTPRINT_FORMAT {
            cache = FootprintCache { format: FOOTPRINT_FORMAT, views: BTreeMap::new() };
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

    /// The record of part `index` of `count`; `Err` says why there is none usable (missing,
    /// unreadable, or of another [`PART_FORMAT`]).
    pub fn read_part_record(&self, index: usize, count: usize) -> std::result::Result<PartRecord, String> {
        let path = self.part_record_path(index, count);
        let missing = || {
            format!("part {index}/{count} has not been fused ({} is missing or unreadable)", path.display())
        };
        let bytes = std::fs::read(&path).map_err(|_| missing())?;
        let value: serde_json::Value = serde_json::from_slice(&bytes).map_err(|_| missing())?;
        let format = value.get("format").and_then(|f| f.as_u64());
        if format != Some(PART_FORMAT as u64) {
            return Err(format!(
                "part {index}/{count} was fused by another cdsmvs (part format {}, this one merges format \
                 {PART_FORMAT}, whose parts keep each point's track): fuse it again ({})",
                format.map_or("unknown".into(), |f| f.to_string()),
                path.display()
            ));
        }
        serde_json::from_value(value).map_err(|_| missing())
    }

    /// How a part record names the part file `path`: relative to the store's root when inside it
    /// (so a moved store still merges), absolute otherwise.
    pub fn part_file_name(&self, path: &Path) -> Result<String> {
        let abs = |p: &Path| std::path::absolute(p).map_err(|e| Error::io(p, e));
        let (root, file) = (abs(&self.root)?, abs(path)?);
        Ok(match file.strip_prefix(&root) {
            Ok(rel) => rel.to_string_lossy().into_owned(),
            Err(_) => file.to_string_lossy().into_owned(),
        })
    }

    /// The part file a record names ([`DepthStore::part_file_name`]).
    pub fn part_file(&self, record: &PartRecord) -> PathBuf {
        let p = Path::new(&record.file);
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.root.join(p)
        }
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
        let rec = self.read_part_record(index, count)?;
        if rec.key != key {
            return Err(format!(
                "part {index}/{count} is stale: it was fused from other views, depth maps or fusion settings \
                 ({})",
                path.display()
            ));
        }
        let file = self.part_file(&rec);
        match sha256_of_file(&file) {
            Ok(sha) if sha == rec.sha256 => Ok(rec),
            Ok(_) => Err(format!(
                "part {index}/{count}: {} differs from its record (changed since it was fused)",
                file.display()
            )),
            Err(e) => Err(format!("part {index}/{count}: {} is missing or unreadable ({e})", file.display())),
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
    /// The part file: relative to the store's root when inside it, else absolute
    /// ([`DepthStore::part_file_name`]).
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

/// Bytes of a point's fixed fields: the vertex record of the cloud, then its origin.
const RECORD: usize = 27 + 12;
const COUNT_DIGITS: usize = 20;
/// Longest track a part file may hold (a track names each view at most once per pixel it
/// agreed with; fusion checks at most this many views).
const MAX_TRACK: usize = 1 << 20;

fn part_header(count: usize) -> String {
    format!(
        "ply\nformat binary_little_endian 1.0\ncomment cdsmvs part {PART_FORMAT}\nelement vertex {count:0COUNT_DIGITS$}\n\
         property float x\nproperty float y\nproperty float z\n\
         property float nx\nproperty float ny\nproperty float nz\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\n\
         property uint view\nproperty uint px\nproperty uint py\n\
         property list uint uint track\nend_header\n"
    )
}

/// A part file being written (to a temporary file, renamed by [`PartWriter::finish`]; dropped
/// unfinished, the temporary file is removed).
pub struct PartWriter {
    path: PathBuf,
    tmp: PathBuf,
    out: Option<BufWriter<File>>,
    count: usize,
    buf: Vec<u8>,
}

impl PartWriter {
    pub fn create(path: &Path) -> Result<Self> {
        let tmp = temp_path(path);
        track(&tmp);
        let mut out = BufWriter::with_capacity(1 << 20, File::create(&tmp).map_err(|e| Error::io(&tmp, e))?);
        out.write_all(part_header(0).as_bytes()).map_err(|e| Error::io(&tmp, e))?;
        Ok(Self { path: path.to_path_buf(), tmp, out: Some(out), count: 0, buf: Vec::new() })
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

    /// Appends a tile of points with their origins and tracks.
    pub fn write(&mut self, p: &crate::fusion::streaming::PointsOut<'_>) -> Result<()> {
        let out = self.out.as_mut().ok_or_else(|| Error::io(&self.tmp, std::io::Error::other("finished")))?;
        if p.track_lens.len() != p.points.len() || p.origins.len() != p.points.len() {
            return Err(Error::Fusion(format!(
                "{} points with {} origins and {} tracks: a part is fused with tracks",
                p.points.len(),
                p.origins.len(),
                p.track_lens.len()
            )));
        }
        let buf = &mut self.buf;
        buf.clear();
        let mut at = 0usize;
        for i in 0..p.points.len() {
            for v in p.points[i].iter().chain(&p.normals[i]) {
                buf.extend_from_slice(&v.to_le_bytes());
            }
            buf.extend_from_slice(&p.colors[i]);
            let o = &p.origins[i];
            for v in [o.view, o.x, o.y, 3 * p.track_lens[i]] {
                buf.extend_from_slice(&v.to_le_bytes());
            }
            let n = p.track_lens[i] as usize;
            let track = p.track_elements.get(at..at + n).ok_or_else(|| {
                Error::Fusion(format!("tracks of {} elements for longer lengths", p.track_elements.len()))
            })?;
            for e in track {
                for v in [e.view, e.x, e.y] {
                    buf.extend_from_slice(&v.to_le_bytes());
                }
            }
            at += n;
        }
        out.write_all(buf).map_err(|e| Error::io(&self.tmp, e))?;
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
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PartPoint {
    pub point: [f32; 3],
    pub normal: [f32; 3],
    pub color: [u8; 3],
    pub origin: PointOrigin,
    /// The views and pixels that made it ([`crate::fusion::Tracks`]: the reference pixel first).
    pub track: Vec<TrackElement>,
}

impl PartPoint {
    /// The fusion order: reference view, tile row, tile column, pixel row, pixel column.
    pub fn order(&self) -> (u32, u32, u32, u32, u32) {
        let o = &self.origin;
        let (tw, th) = (crate::fusion::TILE_W as u32, crate::fusion::TILE_H as u32);
        (o.view, o.y / th, o.x / tw, o.y, o.x)
    }
}

/// A part file read point by point ([`PartReader::advance`], then [`PartReader::head`]).
pub struct PartReader {
    path: PathBuf,
    input: BufReader<File>,
    left: usize,
    head: Option<PartPoint>,
    spare: PartPoint,
}

impl PartReader {
    /// Opens a part file; a part file of another [`PART_FORMAT`] is a named error.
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
        if let Some(v) = header.lines().find_map(|l| l.strip_prefix("comment cdsmvs part ")) {
            if v.trim() != PART_FORMAT.to_string() {
                return Err(Error::Output {
                    path: path.to_path_buf(),
                    msg: format!(
                        "a part file of part format {} (an older cdsmvs: format 1 has no tracks); this cdsmvs \
                         merges format {PART_FORMAT}: fuse the part again (`cdsmvs-run fuse --part K/N`)",
                        v.trim()
                    ),
                });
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
        Ok(Self { path: path.to_path_buf(), input, left: count, head: None, spare: PartPoint::default() })
    }

    /// The point read by the last [`PartReader::advance`] that returned `true`.
    pub fn head(&self) -> Option<&PartPoint> {
        self.head.as_ref()
    }

    /// Reads the next point into [`PartReader::head`] (reusing its buffers); `false` at the end.
    pub fn advance(&mut self) -> Result<bool> {
        if let Some(h) = self.head.take() {
            self.spare = h;
        }
        if self.left == 0 {
            return Ok(false);
        }
        let io = |e| Error::io(&self.path, e);
        let mut rec = [0u8; RECORD + 4];
        self.input.read_exact(&mut rec).map_err(io)?;
        self.left -= 1;
        let f = |k: usize| f32::from_le_bytes([rec[k * 4], rec[k * 4 + 1], rec[k * 4 + 2], rec[k * 4 + 3]]);
        let u = |at: usize| u32::from_le_bytes([rec[at], rec[at + 1], rec[at + 2], rec[at + 3]]);
        let values = u(RECORD) as usize;
        if !values.is_multiple_of(3) || values / 3 > MAX_TRACK {
            return Err(Error::Output {
                path: self.path.clone(),
                msg: format!("a track of {values} values (not view, x, y triples); fuse the part again"),
            });
        }
        let mut p = std::mem::take(&mut self.spare);
        p.point = [f(0), f(1), f(2)];
        p.normal = [f(3), f(4), f(5)];
        p.color = [rec[24], rec[25], rec[26]];
        p.origin = PointOrigin {
            view: u(27),
            x: u(31),
            y: u(35),
            num_consistent: (values / 3).saturating_sub(1) as u32,
        };
        p.track.clear();
        let mut e = [0u8; 12];
        for _ in 0..values / 3 {
            self.input.read_exact(&mut e).map_err(io)?;
            let v = |at: usize| u32::from_le_bytes([e[at], e[at + 1], e[at + 2], e[at + 3]]);
            p.track.push(TrackElement { view: v(0), x: v(4), y: v(8) });
        }
        self.head = Some(p);
        Ok(true)
    }
}

/// Merges part files in the fusion order (each part is in that order), handing `visit` each
/// point, in memory independent of the cloud's size; returns the number of points. A point twice
/// (the same origin in two parts) is an error.
pub fn merge_parts(files: &[PathBuf], mut visit: impl FnMut(&PartPoint) -> Result<()>) -> Result<usize> {
    let mut readers = files.iter().map(|f| PartReader::open(f)).collect::<Result<Vec<_>>>()?;
    for r in readers.iter_mut() {
        r.advance()?;
    }
    let mut last: Option<(u32, u32, u32, u32, u32)> = None;
    let mut count = 0usize;
    loop {
        let best = readers.iter().enumerate().filter_map(|(i, r)| r.head().map(|h| (h.order(), i))).min();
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
        if let Some(h) = readers[i].head() {
            visit(h)?;
            count += 1;
        }
        readers[i].advance()?;
    }
    Ok(count)
}

/// The merged points as a PLY at `out` (the cloud one fuse writes), batch by batch.
pub struct PlySink {
    ply: PlyStream,
    p: Vec<[f32; 3]>,
    n: Vec<[f32; 3]>,
    c: Vec<[u8; 3]>,
}

impl PlySink {
    pub fn create(out: &Path, format: PlyFormat) -> Result<Self> {
        Ok(Self { ply: PlyStream::create(out, format)?, p: Vec::new(), n: Vec::new(), c: Vec::new() })
    }

    pub fn push(&mut self, h: &PartPoint) -> Result<()> {
        self.p.push(h.point);
        self.n.push(h.normal);
        self.c.push(h.color);
        if self.p.len() >= 1 << 16 {
            self.flush()?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        self.ply.write(&self.p, &self.n, &self.c)?;
        self.p.clear();
        self.n.clear();
        self.c.clear();
        Ok(())
    }

    pub fn finish(mut self) -> Result<usize> {
        self.flush()?;
        self.ply.finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::streaming::PointsOut;

    /// A part file keeps every point's origin and track; one of another format is refused by name.
    #[test]
    fn part_files_round_trip_and_refuse_another_format() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.ply");
        let origins = [
            PointOrigin { view: 0, x: 3, y: 4, num_consistent: 2 },
            PointOrigin { view: 1, x: 5, y: 0, num_consistent: 1 },
        ];
        let e = |view, x, y| TrackElement { view, x, y };
        let elements = [e(0, 3, 4), e(2, 7, 8), e(3, 1, 1), e(1, 5, 0), e(0, 9, 9)];
        let mut w = PartWriter::create(&path).unwrap();
        let tile = |lens: &'static [u32]| PointsOut {
            points: &[[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]],
            normals: &[[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]],
            colors: &[[1, 2, 3], [4, 5, 6]],
            origins: &origins,
            track_lens: lens,
            track_elements: &elements,
        };
        let e2 = w.write(&tile(&[])).unwrap_err().to_string();
        assert!(e2.contains("fused with tracks"), "{e2}");
        w.write(&tile(&[3, 2])).unwrap();
        assert_eq!(w.finish().unwrap(), 2);
        let mut r = PartReader::open(&path).unwrap();
        let mut got = Vec::new();
        while r.advance().unwrap() {
            got.push(r.head().unwrap().clone());
        }
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].origin, origins[0]);
        assert_eq!(got[1].origin, origins[1]);
        assert_eq!(got[0].track, elements[..3].to_vec());
        assert_eq!(got[1].track, elements[3..].to_vec());
        assert_eq!(got[1].point, [4.0, 5.0, 6.5]);

        // The first format's header (no tracks): named, with what to do.
        let old = part_header(0)
            .replace(&format!("part {PART_FORMAT}"), "part 1")
            .replace("property list uint uint track\n", "");
        std::fs::write(&path, old).unwrap();
        let e = PartReader::open(&path).err().unwrap().to_string();
        assert!(e.contains("part format 1") && e.contains("fuse the part again"), "{e}");
    }
}
