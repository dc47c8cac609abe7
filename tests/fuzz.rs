//! A fuzzing harness that runs on stable Rust: a seeded mutation loop over the inputs under
//! `tests/fuzz-corpus/<target>/`, one ignored test per reader, each asserting "an error or a value,
//! never a panic" (and no input slower than two seconds). Run with
//!
//! ```sh
//! FUZZ_SECONDS=30 cargo test --release --test fuzz -- --ignored --test-threads=1 --nocapture
//! ```
//!
//! (`make fuzz`). Besides the file readers, the depth store's view records and `store.json` are
//! fuzzed through the store's own readers (a record's files are verified and loaded). `FUZZ_SECONDS` is the budget per target (default 30); `FUZZ_SEED` repeats a run
//! (each target prints its seed and the number of inputs it ran). An input that panics is saved
//! under `target/fuzz-failures/` and named in the failure; add it to the corpus once fixed.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

mod common;

use cdsmvs::io::depth_maps::parse_pfm;
use cdsmvs::io::ply::parse_ply_bytes;
use cdsmvs::scene::cam_file::parse_cam;
use cdsmvs::scene::colmap::{
    parse_cameras_bin, parse_cameras_text, parse_images_bin, parse_images_text, parse_points3d_bin,
    parse_points3d_text,
};
use cdsmvs::scene::middlebury::parse_par;
use cdsmvs::scene::pair::parse_pair;

/// xorshift64*: small, fast, and the same everywhere for a seed.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// Text that tends to break number parsing and size checks.
const TOKENS: &[&str] = &[
    "0",
    "-0",
    "1",
    "-1",
    "nan",
    "NaN",
    "inf",
    "-inf",
    "1e308",
    "1e-320",
    "4294967295",
    "4294967296",
    "18446744073709551615",
    "18446744073709551616",
    "9999999999999999999999",
    "0.5",
    "192.0",
    "\u{feff}",
    "\n",
    "\r\n",
    " ",
    "\t",
    "#",
    "extrinsic",
    "intrinsic",
    "PINHOLE",
    "-",
    ".",
    "e",
    "",
    "\0",
    "é",
];
/// Little-endian words that tend to break binary counts and sizes.
const WORDS: &[u64] =
    &[0, 1, 2, 0xFF, 0xFFFF, 0x7FFF_FFFF, 0xFFFF_FFFF, 1 << 32, 1 << 40, u64::MAX, u64::MAX - 1];

fn mutate(rng: &mut Rng, seed: &[u8], corpus: &[Vec<u8>]) -> Vec<u8> {
    let mut v = seed.to_vec();
    for _ in 0..1 + rng.below(4) {
        let len = v.len();
        match rng.below(11) {
            0 if len > 0 => {
                let i = rng.below(len);
                v[i] ^= 1 << rng.below(8);
            }
            1 if len > 0 => {
                let i = rng.below(len);
                v[i] = [0u8, 0xFF, 0x7F, 0x80, b'\n', b' ', b'-', b'.', b'9', b'0', b'e'][rng.below(11)];
            }
            2 => {
                let i = rng.below(len + 1);
                let n = 1 + rng.below(8);
                let bytes: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                v.splice(i..i, bytes);
            }
            3 if len > 0 => {
                let i = rng.below(len);
                let n = 1 + rng.below((len - i).min(64));
                v.drain(i..i + n);
            }
            4 if len > 0 => {
                // Duplicate a slice (repeats lines, records).
                let i = rng.below(len);
                let n = 1 + rng.below((len - i).min(256));
                let part = v[i..i + n].to_vec();
                let at = rng.below(len + 1);
                v.splice(at..at, part);
            }
            5 if len > 0 => v.truncate(rng.below(len)),
            6 => {
                // Replace a whitespace-delimited token by an interesting one.
                let tok = TOKENS[rng.below(TOKENS.len())].as_bytes();
                let starts: Vec<usize> =
                    (0..len).filter(|&i| i == 0 || v[i - 1].is_ascii_whitespace()).collect();
                if let Some(&s) = starts.get(rng.below(starts.len().max(1))) {
                    let e = (s..len).find(|&i| v[i].is_ascii_whitespace()).unwrap_or(len);
                    v.splice(s..e, tok.iter().copied());
                }
            }
            7 if len >= 8 => {
                let i = rng.below(len - 7);
                let w = WORDS[rng.below(WORDS.len())];
                let bytes = if rng.below(2) == 0 {
                    w.to_le_bytes().to_vec()
                } else {
                    (w as u32).to_le_bytes().to_vec()
                };
                let n = bytes.len().min(len - i);
                v[i..i + n].copy_from_slice(&bytes[..n]);
            }
            8 if len >= 8 => {
                let i = rng.below(len - 7);
                let f = [f64::NAN, f64::INFINITY, -1.0, 0.0, 1e300, -1e-300][rng.below(6)];
                v[i..i + 8].copy_from_slice(&f.to_le_bytes());
            }
            9 => {
                // Splice in part of another corpus input.
                let other = &corpus[rng.below(corpus.len())];
                if !other.is_empty() {
                    let i = rng.below(other.len());
                    let n = 1 + rng.below(other.len() - i);
                    let at = rng.below(len + 1);
                    v.splice(at..at, other[i..i + n].iter().copied());
                }
            }
            _ => {
                let i = rng.below(len + 1);
                let tok = TOKENS[rng.below(TOKENS.len())].as_bytes();
                v.splice(i..i, tok.iter().copied());
            }
        }
    }
    if v.len() > 1 << 16 {
        v.truncate(1 << 16);
    }
    v
}

fn corpus(target: &str) -> Vec<Vec<u8>> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz-corpus").join(target);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    let out: Vec<Vec<u8>> = files.iter().map(|p| std::fs::read(p).unwrap()).collect();
    assert!(!out.is_empty(), "{}: empty corpus", dir.display());
    out
}

fn budget() -> Duration {
    let secs = std::env::var("FUZZ_SECONDS").ok().and_then(|s| s.trim().parse::<f64>().ok()).unwrap_or(30.0);
    Duration::from_secs_f64(secs.max(0.0))
}

fn seed() -> u64 {
    std::env::var("FUZZ_SEED").ok().and_then(|s| s.trim().parse().ok()).unwrap_or_else(|| {
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(1, |d| d.as_nanos() as u64)
    }) | 1
}

/// Runs `parse` on every corpus input, then on mutations of them until the budget is spent.
/// `parse` returns whether the input parsed (a value) or not (an error); a panic fails the test.
fn fuzz(target: &str, parse: impl Fn(&[u8]) -> bool) {
    let corpus = corpus(target);
    let seed = seed();
    let mut rng = Rng(seed);
    let budget = budget();
    let start = Instant::now();
    let (mut runs, mut values) = (0u64, 0u64);
    let mut slowest = Duration::ZERO;
    // Silence the panic message of caught panics; the failure below reports the input.
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let mut failure = None;
    while failure.is_none() && (runs < corpus.len() as u64 || start.elapsed() < budget) {
        let input = if runs < corpus.len() as u64 {
            corpus[runs as usize].clone()
        } else {
            let pick = rng.below(corpus.len());
            mutate(&mut rng, &corpus[pick], &corpus)
        };
        let t = Instant::now();
        let outcome = catch_unwind(AssertUnwindSafe(|| parse(&input)));
        let took = t.elapsed();
        slowest = slowest.max(took);
        runs += 1;
        match outcome {
            Ok(true) => values += 1,
            Ok(false) => {}
            Err(p) => {
                let msg = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()));
                failure = Some((input, format!("panicked: {}", msg.unwrap_or_default())));
                continue;
            }
        }
        if took > Duration::from_secs(2) {
            failure = Some((input, format!("took {:.1} s", took.as_secs_f64())));
        }
    }
    std::panic::set_hook(hook);
    eprintln!(
        "fuzz {target}: {runs} inputs in {:.1} s ({values} parsed, {} refused), slowest {:.2} ms, seed {seed}",
        start.elapsed().as_secs_f64(),
        runs - values,
        slowest.as_secs_f64() * 1e3
    );
    if let Some((input, why)) = failure {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/fuzz-failures");
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(format!("{target}-{seed}-{runs}.bin"));
        std::fs::write(&path, &input).unwrap();
        panic!("fuzz {target}: input {runs} {why}; saved to {} (FUZZ_SEED={seed})", path.display());
    }
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

#[test]
#[ignore = "fuzzing: make fuzz"]
fn fuzz_cam_files() {
    fuzz("cam", |b| parse_cam(&text(b), Path::new("x_cam.txt")).is_ok());
}

#[test]
#[ignore = "fuzzing: make fuzz"]
fn fuzz_pair_files() {
    fuzz("pair", |b| parse_pair(&text(b), Path::new("pair.txt")).is_ok());
}

#[test]
#[ignore = "fuzzing: make fuzz"]
fn fuzz_middlebury_par_files() {
    fuzz("par", |b| parse_par(&text(b), Path::new("x_par.txt")).is_ok());
}

#[test]
#[ignore = "fuzzing: make fuzz"]
fn fuzz_colmap_text() {
    fuzz("colmap_text", |b| {
        let t = text(b);
        let p = Path::new("model.txt");
        // All three readers on every input: the corpus mixes their files.
        let c = parse_cameras_text(&t, p).is_ok();
        let i = parse_images_text(&t, p).is_ok();
        let q = parse_points3d_text(&t, p).is_ok();
        c || i || q
    });
}

#[test]
#[ignore = "fuzzing: make fuzz"]
fn fuzz_colmap_binary() {
    fuzz("colmap_bin", |b| {
        let p = Path::new("model.bin");
        let c = parse_cameras_bin(b, p).is_ok();
        let i = parse_images_bin(b, p).is_ok();
        let q = parse_points3d_bin(b, p).is_ok();
        c || i || q
    });
}

#[test]
#[ignore = "fuzzing: make fuzz"]
fn fuzz_pfm() {
    fuzz("pfm", |b| parse_pfm(b, Path::new("x.pfm")).is_ok());
}

#[test]
#[ignore = "fuzzing: make fuzz"]
fn fuzz_ply() {
    fuzz("ply", |b| parse_ply_bytes(b, Path::new("x.ply")).is_ok());
}

#[test]
#[ignore = "fuzzing: make fuzz"]
fn fuzz_images() {
    // The decoders read files; a mutated header may claim any size, which the pixel limit
    // (lowered here to keep each input fast) must refuse before decoding.
    cdsmvs::io::images::set_max_image_pixels(1 << 20);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("input");
    fuzz("image", |b| {
        std::fs::write(&path, b).unwrap();
        cdsmvs::io::images::load_rgb8(&path).is_ok()
    });
}

/// A store with one view written from fixed arrays (the same bytes, so the same hashes, as the
/// record in `tests/fuzz-corpus/store_record/`), its settings and its inputs.
fn fuzz_store(
    root: &Path,
) -> (cdsmvs::store::DepthStore, cdsmvs::store::EstimateSettings, cdsmvs::store::ViewInputs) {
    use cdsmvs::engine::cascade::BaseRange;
    use cdsmvs::store::record::{CameraRecord, ImageInput};
    use cdsmvs::store::{DepthStore, EstimateSettings, ViewInputs, ViewParts};
    let settings = EstimateSettings {
        engine_version: "0.1.0".into(),
        models_manifest_sha256: "00".repeat(32),
        views: 3,
        numdepth: 192,
        ndepths: [48, 32, 8],
        ratios: [4.0, 1.5, 0.75],
        interval_scale: 1.06,
        resolution: "exact 16x8".into(),
        temperature: 0.01,
        bbox_margin: 0.02,
        computation: [("precision", "fp32"), ("backend", "native"), ("conv", "fast")]
            .map(|(k, v)| (k.into(), v.into()))
            .into(),
    };
    let camera = cdsmvs::Camera::new(
        nalgebra::Matrix3::new(20.0, 0.0, 8.0, 0.0, 20.0, 4.0, 0.0, 0.0, 1.0),
        nalgebra::Matrix4::identity(),
    );
    let image = |view: &str| ImageInput {
        view: view.into(),
        file: format!("{view}.jpg"),
        sha256: "11".repeat(32),
        camera: CameraRecord::from(&camera),
        depth_range: Some((1.0, 0.01, Some(2.92), Some(192))),
        undistorted_from: None,
        mask_sha256: None,
    };
    let inputs = ViewInputs { reference: image("0"), sources: vec![image("1"), image("2")] };
    let store = DepthStore::create(root, &settings, false).unwrap();
    let depth = ndarray::Array2::from_shape_fn((8, 16), |(y, x)| 1.0 + 0.01 * (y * 16 + x) as f32);
    let conf: Vec<ndarray::Array2<f32>> =
        [(2, 4), (4, 8), (8, 16)].iter().map(|&s| ndarray::Array2::from_elem(s, 0.75f32)).collect();
    let colors = ndarray::Array3::from_shape_fn((8, 16, 3), |(y, x, c)| (y * 16 + x + c) as u8);
    let range = BaseRange { depth_min: 1.0, interval: 0.0106, depth_max: 3.0246, num: 192 };
    let parts = ViewParts {
        depth: &depth,
        camera: &camera,
        range: &range,
        confidences: &conf.iter().collect::<Vec<_>>(),
        colors: &colors,
    };
    store.write_parts("0", &settings, &inputs, &parts).unwrap();
    (store, settings, inputs)
}

/// The corpus of the two store targets is what [`fuzz_store`] writes (so the record's hashes are
/// those of the files the fuzz targets write): checked here, written with `FUZZ_WRITE_CORPUS=1`
/// when the store's layout changes.
#[test]
fn store_corpus_is_what_the_store_writes() {
    let dir = tempfile::tempdir().unwrap();
    fuzz_store(dir.path());
    let corpus = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz-corpus");
    for (from, target, name) in
        [("records/0.json", "store_record", "view.json"), ("store.json", "store_json", "store.json")]
    {
        let want = std::fs::read(dir.path().join(from)).unwrap();
        let path = corpus.join(target).join(name);
        if std::env::var("FUZZ_WRITE_CORPUS").is_ok_and(|v| v == "1") {
            std::fs::create_dir_all(corpus.join(target)).unwrap();
            std::fs::write(&path, &want).unwrap();
        }
        let have = std::fs::read(&path).unwrap_or_default();
        assert!(
            have == want,
            "{} is not what the store writes; rerun with FUZZ_WRITE_CORPUS=1",
            path.display()
        );
    }
}

#[test]
#[ignore = "fuzzing: make fuzz"]
fn fuzz_store_records() {
    // A view's record as fuse and estimate read it: parsed, checked against the run, its files
    // verified and loaded (a mutated record still names the real files, with their real hashes).
    let dir = tempfile::tempdir().unwrap();
    let (store, settings, inputs) = fuzz_store(dir.path());
    let path = store.record_path("0");
    fuzz("store_record", |b| {
        std::fs::write(&path, b).unwrap();
        let status = store.status("0", &settings, &inputs);
        let Ok(Some(record)) = store.read_record("0") else { return false };
        let mut fine = matches!(status, cdsmvs::store::ViewStatus::Current(_));
        if let Some(out) = &record.outputs {
            let mask = cdsmvs::pipeline::DepthMask::default();
            fine &= store.load_view("0", out, None, &mask).is_ok();
        }
        fine
    });
}

#[test]
#[ignore = "fuzzing: make fuzz"]
fn fuzz_store_json() {
    // store.json as `fuse` (open) and `estimate` (create, with and without --restart) read it.
    let dir = tempfile::tempdir().unwrap();
    let (store, settings, _) = fuzz_store(dir.path());
    let path = store.root.join("store.json");
    fuzz("store_json", |b| {
        std::fs::write(&path, b).unwrap();
        let opened = cdsmvs::store::DepthStore::open(&store.root).is_ok();
        let created = cdsmvs::store::DepthStore::create(&store.root, &settings, false).is_ok();
        // --restart recovers from any store.json, and leaves one that opens with its settings.
        cdsmvs::store::DepthStore::create(&store.root, &settings, true).expect("--restart always recovers");
        let (_, back) = cdsmvs::store::DepthStore::open(&store.root).expect("a store after --restart");
        assert_eq!(back, settings);
        opened && created
    });
}

#[test]
#[ignore = "fuzzing: make fuzz"]
fn fuzz_checkpoints() {
    // Whole archives: the zip reader, then (for inputs whose CRCs still hold) the rest.
    fuzz("checkpoint", |b| match cdsmvs::checkpoint::read_state_dict(b) {
        Ok(sd) => cdsmvs::checkpoint::arch::check(&sd).is_ok() || !sd.is_empty(),
        Err(_) => false,
    });
}

#[test]
#[ignore = "fuzzing: make fuzz"]
fn fuzz_checkpoint_pickles() {
    // The pickle VM, and the tensors it describes against the seed's real storages.
    let seed =
        std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz-corpus/checkpoint/seed.torch"))
            .unwrap();
    let storages: Vec<(String, Vec<u8>)> = cdsmvs::checkpoint::zip::entries(&seed)
        .unwrap()
        .into_iter()
        .filter(|e| e.name.starts_with("archive/data/"))
        .map(|e| (e.name.clone(), seed[e.start..e.start + e.len].to_vec()))
        .collect();
    fuzz("pickle", |b| {
        let loaded = cdsmvs::checkpoint::pickle::load(b).is_ok();
        let mut entries = vec![("archive/data.pkl".to_string(), b.to_vec())];
        entries.extend(storages.iter().cloned());
        cdsmvs::checkpoint::read_state_dict(&common::stored_zip(&entries)).is_ok() || loaded
    });
}
