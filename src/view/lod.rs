//! The cloud's level of detail: a subsample pyramid. The points are put in a fixed pseudo-random
//! order once, so every prefix is an even subsample of the whole cloud; level 0 is the first
//! [`FIRST_LEVEL`] points and each further level doubles what the viewer holds. The browser draws
//! level 0 at once and asks for the next levels as one zooms in.
//!
//! Each level is sent as the bytes [`encode_level`] makes (13 bytes a point), and the whole
//! pyramid is cached beside the cloud (`CLOUD.lod`, written atomically) under a key of the PLY's
//! size, modification time and SHA-256 (and of the depth maps the confidences came from), so a
//! second start reads it back instead of shuffling millions of points again.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::UNIX_EPOCH;

use serde::{Deserialize, Serialize};
use sha2::Digest;

use crate::error::{Error, Result};
use crate::io::ply::PlyData;

/// Points in level 0 (the first picture).
pub const FIRST_LEVEL: usize = 1 << 18;
/// Bytes a point takes in an encoded level: position 3 x u16, colour 3 x u8, normal 3 x i8,
/// confidence u8.
pub const BYTES_PER_POINT: usize = 13;
const MAGIC: &[u8; 12] = b"CDSMVS-LOD2\n";

/// What a cached pyramid was made from: reading a cache whose key differs rebuilds it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LodKey {
    pub ply_size: u64,
    pub ply_mtime_ns: u128,
    pub ply_sha256: String,
    /// Identity of the depth maps the per-point confidences came from (empty: none).
    pub support: String,
}

impl LodKey {
    /// The key of the PLY at `path` (its size, modification time and SHA-256) with `support`.
    pub fn of_file(path: &Path, support: String) -> Result<Self> {
        let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
        let mtime = meta.modified().map_err(|e| Error::io(path, e))?;
        let ply_mtime_ns = mtime.duration_since(UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
        let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let mut hasher = sha2::Sha256::new();
        let mut buf = vec![0u8; 1 << 20];
        loop {
            let n = f.read(&mut buf).map_err(|e| Error::io(path, e))?;
            if n == 0 {
                break;
            }
            hasher.update(&buf[..n]);
        }
        let ply_sha256 = hasher.finalize().iter().map(|b| format!("{b:02x}")).collect();
        Ok(Self { ply_size: meta.len(), ply_mtime_ns, ply_sha256, support })
    }
}

/// The header of a pyramid (also what the viewer's `meta.json` says about the cloud).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LodHeader {
    pub key: LodKey,
    pub points: usize,
    /// Points in each level, in order.
    pub levels: Vec<usize>,
    pub bbox_min: [f32; 3],
    pub bbox_max: [f32; 3],
    pub has_normals: bool,
    pub has_colors: bool,
    pub has_confidence: bool,
    /// Per view of the support pass: cloud points that view's depth map confirms.
    pub support_per_view: Vec<usize>,
}

/// The pyramid: its header and each level's encoded bytes.
#[derive(Debug, Clone)]
pub struct Lod {
    pub header: LodHeader,
    pub levels: Vec<Vec<u8>>,
}

/// Where the pyramid of `ply` is cached: `ply` with `.lod` appended.
pub fn cache_path(ply: &Path) -> PathBuf {
    let mut name = ply.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(".lod");
    ply.with_file_name(name)
}

/// The number of points in each level of a cloud of `n` points.
pub fn level_sizes(n: usize) -> Vec<usize> {
    let mut out = Vec::new();
    let mut held = 0usize;
    while held < n {
        let next = if held == 0 { FIRST_LEVEL } else { held };
        let take = next.min(n - held);
        out.push(take);
        held += take;
    }
    out
}

/// The fixed pseudo-random order the pyramid puts `n` points in (Fisher-Yates over SplitMix64).
pub fn shuffle_order(n: usize) -> Vec<u32> {
    let mut order: Vec<u32> = (0..n as u32).collect();
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    for i in (1..n).rev() {
        state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        let j = (z % (i as u64 + 1)) as usize;
        order.swap(i, j);
    }
    order
}

/// The box of the finite points (zero for none).
pub(super) fn bbox(points: &[[f32; 3]]) -> ([f32; 3], [f32; 3]) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points.iter().filter(|p| p.iter().all(|v| v.is_finite())) {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    if lo[0] > hi[0] {
        return ([0.0; 3], [0.0; 3]);
    }
    (lo, hi)
}

/// Encodes the points `ids` of `cloud` as one level: all positions (3 x u16 little-endian,
/// quantised over the box `lo..hi`), then colours (3 x u8), normals (3 x i8, x127) and
/// confidences (u8, x255), each block one after the other.
pub fn encode_level(
    cloud: &PlyData,
    confidence: Option<&[u8]>,
    ids: &[u32],
    lo: [f32; 3],
    hi: [f32; 3],
) -> Vec<u8> {
    let n = ids.len();
    let mut out = Vec::with_capacity(n * BYTES_PER_POINT);
    let scale: Vec<f32> =
        (0..3).map(|k| if hi[k] > lo[k] { 65535.0 / (hi[k] - lo[k]) } else { 0.0 }).collect();
    for &i in ids {
        let p = cloud.points[i as usize];
        for k in 0..3 {
            let q =
                if p[k].is_finite() { ((p[k] - lo[k]) * scale[k]).round().clamp(0.0, 65535.0) } else { 0.0 };
            out.extend((q as u16).to_le_bytes());
        }
    }
    for &i in ids {
        let c = cloud.colors.as_ref().map_or([200, 200, 200], |c| c[i as usize]);
        out.extend(c);
    }
    for &i in ids {
        let nrm = cloud.normals.as_ref().map_or([0.0; 3], |v| v[i as usize]);
        out.extend(
            nrm.map(|v| if v.is_finite() { (v.clamp(-1.0, 1.0) * 127.0).round() as i8 as u8 } else { 0 }),
        );
    }
    for &i in ids {
        out.push(confidence.map_or(0, |c| c[i as usize]));
    }
    out
}

/// Builds the pyramid of `cloud`; `confidence` (one byte a point) and `support_per_view` come from
/// [`super::support`].
pub fn build(cloud: &PlyData, key: LodKey, confidence: Option<&[u8]>, support_per_view: Vec<usize>) -> Lod {
    let n = cloud.points.len();
    let order = shuffle_order(n);
    let (lo, hi) = bbox(&cloud.points);
    let sizes = level_sizes(n);
    let mut levels = Vec::with_capacity(sizes.len());
    let mut at = 0;
    for &s in &sizes {
        levels.push(encode_level(cloud, confidence, &order[at..at + s], lo, hi));
        at += s;
    }
    let header = LodHeader {
        key,
        points: n,
        levels: sizes,
        bbox_min: lo,
        bbox_max: hi,
        has_normals: cloud.normals.is_some(),
        has_colors: cloud.colors.is_some(),
        has_confidence: confidence.is_some(),
        support_per_view,
    };
    Lod { header, levels }
}

/// Writes `lod` to `path` atomically: magic, header length (u32 LE), header JSON, the levels.
pub fn write_cache(path: &Path, lod: &Lod) -> Result<()> {
    let header = serde_json::to_vec(&lod.header)
        .map_err(|e| Error::Output { path: path.to_path_buf(), msg: format!("header: {e}") })?;
    crate::io::atomic::write_atomic_io(path, |w| {
        use std::io::Write;
        w.write_all(MAGIC)?;
        w.write_all(&(header.len() as u32).to_le_bytes())?;
        w.write_all(&header)?;
        for l in &lod.levels {
            w.write_all(l)?;
        }
        Ok(())
    })
}

/// Reads the cached pyramid at `path` when it exists and was made under `key`; `Ok(None)` when it
/// is absent, of another key, or not a whole cache file (it is then rebuilt).
pub fn read_cache(path: &Path, key: &LodKey) -> Result<Option<Lod>> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(Error::io(path, e)),
    };
    Ok(parse_cache(&bytes, key))
}

fn parse_cache(bytes: &[u8], key: &LodKey) -> Option<Lod> {
    let rest = bytes.strip_prefix(MAGIC.as_slice())?;
    let len = u32::from_le_bytes(rest.get(..4)?.try_into().ok()?) as usize;
    let header: LodHeader = serde_json::from_slice(rest.get(4..4 + len)?).ok()?;
    if &header.key != key || header.levels.iter().sum::<usize>() != header.points {
        return None;
    }
    let mut at = 4 + len;
    let mut levels = Vec::with_capacity(header.levels.len());
    for &n in &header.levels {
        let end = at.checked_add(n.checked_mul(BYTES_PER_POINT)?)?;
        levels.push(rest.get(at..end)?.to_vec());
        at = end;
    }
    (at == rest.len()).then_some(Lod { header, levels })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(n: usize) -> PlyData {
        PlyData {
            points: (0..n).map(|i| [i as f32, (i % 7) as f32, -(i as f32)]).collect(),
            normals: Some(vec![[0.0, 0.0, 1.0]; n]),
            colors: Some((0..n).map(|i| [(i % 256) as u8, 1, 2]).collect()),
        }
    }

    fn key() -> LodKey {
        LodKey { ply_size: 1, ply_mtime_ns: 2, ply_sha256: "ab".into(), support: String::new() }
    }

    #[test]
    fn levels_double_and_cover_the_cloud() {
        assert_eq!(level_sizes(0), Vec::<usize>::new());
        assert_eq!(level_sizes(10), vec![10]);
        let n = 3_700_000;
        let s = level_sizes(n);
        assert_eq!(s.iter().sum::<usize>(), n);
        assert_eq!(&s[..4], &[FIRST_LEVEL, FIRST_LEVEL, 2 * FIRST_LEVEL, 4 * FIRST_LEVEL]);
        let mut o = shuffle_order(1000);
        assert_ne!(o, (0..1000).collect::<Vec<u32>>());
        assert_eq!(o, shuffle_order(1000), "the same order every time");
        o.sort_unstable();
        assert_eq!(o, (0..1000).collect::<Vec<u32>>(), "a permutation");
    }

    #[test]
    fn encoding_quantises_within_the_box() {
        let c = cloud(5);
        let (lo, hi) = bbox(&c.points);
        let bytes = encode_level(&c, Some(&[0, 64, 128, 192, 255]), &[4, 0], lo, hi);
        assert_eq!(bytes.len(), 2 * BYTES_PER_POINT);
        let q = |i: usize| u16::from_le_bytes([bytes[2 * i], bytes[2 * i + 1]]);
        assert_eq!((q(0), q(2)), (65535, 0), "point 4: x at the top, z at the bottom");
        assert_eq!((q(3), q(5)), (0, 65535), "point 0");
        assert_eq!(&bytes[12..15], &[4, 1, 2], "colours follow the positions");
        assert_eq!(bytes[18 + 2], 127, "normal z");
        assert_eq!(&bytes[24..26], &[255, 0], "confidences last");
    }

    #[test]
    fn cache_round_trips_and_refuses_other_keys_and_truncation() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.ply.lod");
        let lod = build(&cloud(300_000), key(), None, vec![]);
        assert_eq!(lod.levels.len(), 2);
        write_cache(&path, &lod).unwrap();
        let back = read_cache(&path, &key()).unwrap().unwrap();
        assert_eq!(back.header, lod.header);
        assert_eq!(back.levels, lod.levels);
        let other = LodKey { ply_size: 9, ..key() };
        assert!(read_cache(&path, &other).unwrap().is_none());
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 1]).unwrap();
        assert!(read_cache(&path, &key()).unwrap().is_none(), "a truncated cache is rebuilt");
        assert!(read_cache(&dir.path().join("none"), &key()).unwrap().is_none());
    }
}
