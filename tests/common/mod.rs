//! Helpers shared by the integration tests: ../shared lookup and a small .npz reader.
#![allow(dead_code)]

use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use cdsmvs::geometry::camera::Camera;
use nalgebra::{Matrix3, Matrix4};
use ndarray::{ArrayD, IxDyn};

/// A file under `../shared`, or `None` (with a one-line reason) when it is absent. Under `CI=true`
/// an absent file fails the test.
pub fn shared_file(rel: &str) -> Option<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared").join(rel);
    if p.exists() {
        return Some(p);
    }
    if std::env::var("CI").as_deref() == Ok("true") {
        panic!("{} is missing (CI=true requires ../shared)", p.display());
    }
    eprintln!("skipping: {} not found", p.display());
    None
}

/// A zip of stored entries, as torch.save writes them, with right CRCs (the checkpoint tests build
/// archives whose pickle or storages they change, past the archive's own checks).
pub fn stored_zip(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut central = Vec::new();
    for (name, data) in entries {
        let offset = out.len() as u32;
        let crc = cdsmvs::checkpoint::zip::crc32(data);
        let sizes = [crc.to_le_bytes(), (data.len() as u32).to_le_bytes(), (data.len() as u32).to_le_bytes()]
            .concat();
        out.extend_from_slice(&[0x50, 0x4b, 0x03, 0x04, 20, 0, 0, 0, 0, 0, 0, 0, 0, 0]);
        out.extend_from_slice(&sizes);
        out.extend_from_slice(&(name.len() as u16).to_le_bytes());
        out.extend_from_slice(&[0, 0]);
        out.extend_from_slice(name.as_bytes());
        out.extend_from_slice(data);
        central.extend_from_slice(&[0x50, 0x4b, 0x01, 0x02, 20, 0, 20, 0, 0, 0, 0, 0, 0, 0, 0, 0]);
        central.extend_from_slice(&sizes);
        central.extend_from_slice(&(name.len() as u16).to_le_bytes());
        central.extend_from_slice(&[0; 12]);
        central.extend_from_slice(&offset.to_le_bytes());
        central.extend_from_slice(name.as_bytes());
    }
    let at = out.len() as u32;
    out.extend_from_slice(&central);
    let n = (entries.len() as u16).to_le_bytes();
    out.extend_from_slice(&[0x50, 0x4b, 0x05, 0x06, 0, 0, 0, 0, n[0], n[1], n[0], n[1]]);
    out.extend_from_slice(&(central.len() as u32).to_le_bytes());
    out.extend_from_slice(&at.to_le_bytes());
    out.extend_from_slice(&[0, 0]);
    out
}

// ---- A small reader for numpy .npz (a zip of .npy files, here deflated) ----

fn u16_at(b: &[u8], o: usize) -> usize {
    u16::from_le_bytes([b[o], b[o + 1]]) as usize
}
fn u32_at(b: &[u8], o: usize) -> usize {
    u32::from_le_bytes(b[o..o + 4].try_into().unwrap()) as usize
}
fn u64_at(b: &[u8], o: usize) -> usize {
    u64::from_le_bytes(b[o..o + 8].try_into().unwrap()) as usize
}

/// All members of a zip archive by name, decompressed. Handles stored and deflated members and the
/// zip64 extra fields numpy writes.
pub fn read_zip(bytes: &[u8]) -> HashMap<String, Vec<u8>> {
    let eocd =
        (0..bytes.len() - 21).rev().find(|&i| u32_at(bytes, i) == 0x0605_4b50).expect("no zip end record");
    let (mut count, mut cd) = (u16_at(bytes, eocd + 10), u32_at(bytes, eocd + 16));
    if cd == 0xFFFF_FFFF || count == 0xFFFF {
        let loc = eocd - 20;
        assert_eq!(u32_at(bytes, loc), 0x0706_4b50, "zip64 locator");
        let z = u64_at(bytes, loc + 8);
        count = u64_at(bytes, z + 32);
        cd = u64_at(bytes, z + 48);
    }
    let mut out = HashMap::new();
    let mut p = cd;
    for _ in 0..count {
        assert_eq!(u32_at(bytes, p), 0x0201_4b50, "central directory entry");
        let method = u16_at(bytes, p + 10);
        let mut csize = u32_at(bytes, p + 20);
        let mut usize_ = u32_at(bytes, p + 24);
        let (nlen, xlen, clen) = (u16_at(bytes, p + 28), u16_at(bytes, p + 30), u16_at(bytes, p + 32));
        let mut off = u32_at(bytes, p + 42);
        let name = String::from_utf8_lossy(&bytes[p + 46..p + 46 + nlen]).into_owned();
        // zip64 extra: the 0xFFFFFFFF fields follow in the order usize, csize, offset.
        let mut e = p + 46 + nlen;
        let end = e + xlen;
        while e + 4 <= end {
            let (id, len) = (u16_at(bytes, e), u16_at(bytes, e + 2));
            if id == 1 {
                let mut q = e + 4;
                for field in [&mut usize_, &mut csize, &mut off] {
                    if *field == 0xFFFF_FFFF {
                        *field = u64_at(bytes, q);
                        q += 8;
                    }
                }
            }
            e += 4 + len;
        }
        assert_eq!(u32_at(bytes, off), 0x0403_4b50, "local header");
        let data = off + 30 + u16_at(bytes, off + 26) + u16_at(bytes, off + 28);
        let raw = &bytes[data..data + csize];
        let content = match method {
            0 => raw.to_vec(),
            8 => {
                let mut v = Vec::with_capacity(usize_);
                flate2::read::DeflateDecoder::new(raw).read_to_end(&mut v).unwrap();
                v
            }
            m => panic!("zip method {m}"),
        };
        assert_eq!(content.len(), usize_);
        out.insert(name, content);
        p += 46 + nlen + xlen + clen;
    }
    out
}

/// A little-endian, C-order .npy array as f64 (f4, f8 and i8 are enough here).
pub fn parse_npy(b: &[u8]) -> ArrayD<f64> {
    assert_eq!(&b[..6], b"\x93NUMPY");
    let (hlen, start) = if b[6] == 1 { (u16_at(b, 8), 10) } else { (u32_at(b, 8), 12) };
    let header = std::str::from_utf8(&b[start..start + hlen]).unwrap();
    let field = |key: &str| {
        let i = header.find(key).unwrap() + key.len();
        header[i..].trim_start_matches([':', ' ']).to_string()
    };
    let descr = field("'descr'");
    let descr = &descr[1..4];
    assert!(field("'fortran_order'").starts_with("False"));
    let shape_s = field("'shape'");
    let shape: Vec<usize> = shape_s[1..shape_s.find(')').unwrap()]
        .split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| s.trim().parse().unwrap())
        .collect();
    let data = &b[start + hlen..];
    let vals: Vec<f64> = match descr {
        "<f4" => data.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64).collect(),
        "<f8" => data.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect(),
        "<i8" => data.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f64).collect(),
        d => panic!("npy dtype {d}"),
    };
    ArrayD::from_shape_vec(IxDyn(&shape), vals).unwrap()
}

pub struct Npz(HashMap<String, Vec<u8>>);

impl Npz {
    pub fn open(p: &Path) -> Npz {
        Npz(read_zip(&std::fs::read(p).unwrap()))
    }
    pub fn get(&self, name: &str) -> ArrayD<f64> {
        parse_npy(&self.0[&format!("{name}.npy")])
    }
    pub fn f32(&self, name: &str) -> ArrayD<f32> {
        self.get(name).mapv(|v| v as f32)
    }
}

/// Camera `i` of a fixture (its `intrinsics` and `extrinsics` arrays).
pub fn fixture_camera(npz: &Npz, i: usize) -> Camera {
    let k = npz.get("intrinsics");
    let e = npz.get("extrinsics");
    Camera::new(Matrix3::from_fn(|r, c| k[[i, r, c]]), Matrix4::from_fn(|r, c| e[[i, r, c]]))
}

/// The published weights exported by `make official-models` into `build/official`; `None` (with a
/// one-line reason) when absent, a failure under `CI=true`.
pub fn official_models() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("build/official");
    if dir.join("manifest.json").is_file() {
        return Some(dir);
    }
    if std::env::var("CI").as_deref() == Ok("true") {
        panic!("{} is missing: run `make official-models` (CI=true requires it)", dir.display());
    }
    eprintln!("skipping: {} not found (run `make official-models`)", dir.display());
    None
}

// ---- The golden fixtures as engine problems, and their tolerances ----

/// The value at percentile `p` (0-100) of `v`.
pub fn percentile(mut v: Vec<f64>, p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * p / 100.0).round() as usize]
}

/// The depth problem of a fixture: its exact network inputs, cameras and base hypotheses.
pub fn fixture_problem(npz: &Npz) -> cdsmvs::engine::DepthProblem {
    let images = npz.f32("images");
    let v = images.shape()[0];
    let dv = npz.get("depth_values");
    let n = dv.len();
    cdsmvs::engine::DepthProblem {
        images: (0..v)
            .map(|i| images.slice(ndarray::s![i, .., .., ..]).to_owned().into_dimensionality().unwrap())
            .collect::<Vec<ndarray::Array3<f32>>>(),
        cameras: (0..v).map(|i| fixture_camera(npz, i)).collect(),
        range: cdsmvs::engine::cascade::BaseRange {
            depth_min: dv[[0]],
            interval: dv[[1]] - dv[[0]],
            depth_max: dv[[n - 1]],
            num: n as u32,
        },
        reference: 0,
        view_indices: (0..v).collect(),
        content_size: None,
        mask: None,
    }
}

/// Asserts `est` meets the fixture: refined depth within p99 0.01 and p99.9 0.05 depth
/// intervals, every stage's confidence within p99.9 5e-3.
pub fn assert_meets_fixture(
    name: &str,
    est: &cdsmvs::engine::DepthEstimate,
    problem: &cdsmvs::engine::DepthProblem,
    npz: &Npz,
) {
    let iv = problem.range.interval;
    let want = npz.get("depth");
    assert_eq!(est.depth.dim(), (want.shape()[0], want.shape()[1]));
    let err: Vec<f64> =
        est.depth.iter().zip(want.iter()).map(|(a, b)| (f64::from(*a) - b).abs() / iv).collect();
    let (p99, p999) = (percentile(err.clone(), 99.0), percentile(err, 99.9));
    eprintln!("{name}: refined depth |error| p99 {p99:.5} p99.9 {p999:.5} intervals");
    assert!(p99 <= 0.01 && p999 <= 0.05, "{name}: p99 {p99} p99.9 {p999}");
    for s in 0..3 {
        let want = npz.get(&format!("stage{}_confidence", s + 1));
        let got = &est.stages[s].confidence;
        assert_eq!(got.len(), want.len());
        let err: Vec<f64> = got.iter().zip(want.iter()).map(|(a, b)| (f64::from(*a) - b).abs()).collect();
        let p = percentile(err, 99.9);
        eprintln!("{name}: stage {} confidence p99.9 {p:.2e}", s + 1);
        assert!(p <= 5e-3, "{name} stage {} confidence p99.9 {p}", s + 1);
    }
}

/// The ONNX Runtime library for tests that open an engine through the library (which itself
/// searches only the system's folders, see `cdsmvs::onnx::locate`): the search an installed
/// program makes, from this checkout (its `.venv` of `make venv-runtime`), else the system's.
pub fn ort_library() -> Option<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let search = cdsmvs::onnx::runtime::OrtSearch { exe: None, cwd: Some(root) };
    cdsmvs::onnx::runtime::find_onnxruntime(None, &search).ok()
}
