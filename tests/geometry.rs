//! Geometry against independent implementations and the published model's fixture: resizing,
//! epipoles, the cascade schedule and homography warping.

use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use cdsmvs::camera::{Camera, DepthRange};
use cdsmvs::cascade::{self, BaseRange};
use cdsmvs::epipole::{half_res_epipoles, Epipole};
use cdsmvs::image_io::{downsample_nearest2, load_rgb, resize_bilinear};
use cdsmvs::warp::{self, WarpMatrix};
use cdsmvs::Scene;
use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};
use ndarray::{Array2, Array3, ArrayD, IxDyn};

/// A file under `../shared`, or `None` (with a one-line reason) when it is absent. Under `CI=true`
/// an absent file fails the test.
fn shared_file(rel: &str) -> Option<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared")
        .join(rel);
    if p.exists() {
        return Some(p);
    }
    if std::env::var("CI").as_deref() == Ok("true") {
        panic!("{} is missing (CI=true requires ../shared)", p.display());
    }
    eprintln!("skipping: {} not found", p.display());
    None
}

const FIXTURE: &str = "fixtures/official/dtu_scan24_ref0_320x256_v3.npz";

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
fn read_zip(bytes: &[u8]) -> HashMap<String, Vec<u8>> {
    let eocd = (0..bytes.len() - 21)
        .rev()
        .find(|&i| u32_at(bytes, i) == 0x0605_4b50)
        .expect("no zip end record");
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
        let (nlen, xlen, clen) = (
            u16_at(bytes, p + 28),
            u16_at(bytes, p + 30),
            u16_at(bytes, p + 32),
        );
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
                flate2::read::DeflateDecoder::new(raw)
                    .read_to_end(&mut v)
                    .unwrap();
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
fn parse_npy(b: &[u8]) -> ArrayD<f64> {
    assert_eq!(&b[..6], b"\x93NUMPY");
    let (hlen, start) = if b[6] == 1 {
        (u16_at(b, 8), 10)
    } else {
        (u32_at(b, 8), 12)
    };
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
        "<f4" => data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
            .collect(),
        "<f8" => data
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect(),
        "<i8" => data
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f64)
            .collect(),
        d => panic!("npy dtype {d}"),
    };
    ArrayD::from_shape_vec(IxDyn(&shape), vals).unwrap()
}

struct Npz(HashMap<String, Vec<u8>>);

impl Npz {
    fn open(p: &Path) -> Npz {
        Npz(read_zip(&std::fs::read(p).unwrap()))
    }
    fn get(&self, name: &str) -> ArrayD<f64> {
        parse_npy(&self.0[&format!("{name}.npy")])
    }
    fn f32(&self, name: &str) -> ArrayD<f32> {
        self.get(name).mapv(|v| v as f32)
    }
}

fn fixture() -> Option<Npz> {
    shared_file(FIXTURE).map(|p| Npz::open(&p))
}

fn fixture_camera(npz: &Npz, i: usize) -> Camera {
    let k = npz.get("intrinsics");
    let e = npz.get("extrinsics");
    let k = Matrix3::from_fn(|r, c| k[[i, r, c]]);
    let e = Matrix4::from_fn(|r, c| e[[i, r, c]]);
    Camera::new(k, e)
}

// ---- A tiny deterministic generator ----

struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

// ---- Resizing ----

fn naive_resize(img: &Array3<f32>, oh: usize, ow: usize) -> Array3<f32> {
    let (c, h, w) = img.dim();
    let coord = |d: usize, n_in: usize, n_out: usize| {
        let s = ((d as f64 + 0.5) * n_in as f64 / n_out as f64 - 0.5).max(0.0);
        let i0 = (s.floor() as usize).min(n_in - 1);
        let i1 = (i0 + 1).min(n_in - 1);
        let a = if i0 == n_in - 1 { 0.0 } else { s - i0 as f64 };
        (i0, i1, a)
    };
    Array3::from_shape_fn((c, oh, ow), |(k, y, x)| {
        let (y0, y1, b) = coord(y, h, oh);
        let (x0, x1, a) = coord(x, w, ow);
        let v = |yy: usize, xx: usize| img[[k, yy, xx]] as f64;
        ((1.0 - b) * ((1.0 - a) * v(y0, x0) + a * v(y0, x1))
            + b * ((1.0 - a) * v(y1, x0) + a * v(y1, x1))) as f32
    })
}

#[test]
fn resize_matches_naive_implementation() {
    let mut rng = Lcg(7);
    let img = Array3::from_shape_fn((3, 37, 53), |_| rng.next() as f32);
    for (oh, ow) in [(37, 53), (12, 20), (64, 128), (25, 11), (1, 1), (74, 106)] {
        let a = resize_bilinear(&img, oh, ow);
        let b = naive_resize(&img, oh, ow);
        let err = a
            .iter()
            .zip(b.iter())
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(err < 2e-6, "{oh}x{ow}: {err}");
    }
}

#[test]
fn resize_of_dtu_image_matches_fixture_input() {
    let (Some(npz), Some(img)) = (
        fixture(),
        shared_file("data/dtu_scan24/images/00000000.jpg"),
    ) else {
        return;
    };
    let want = npz.f32("images");
    let img = load_rgb(&img).unwrap();
    assert_eq!(img.dim(), (3, 1200, 1600));
    let got = resize_bilinear(&img, 256, 320);
    let mut max = 0.0f32;
    let mut sum = 0.0f64;
    for ((c, y, x), v) in got.indexed_iter() {
        let d = (v - want[[0, c, y, x]]).abs();
        max = max.max(d);
        sum += d as f64;
    }
    let mean = sum / got.len() as f64;
    // libjpeg-turbo decoding plus OpenCV-style resampling: equal to the reference input up to
    // float rounding (the fixture was made with OpenCV; torch's bilinear agrees to 1e-7).
    assert!(max < 1e-6 && mean < 1e-7, "max {max} mean {mean}");
    // The fixture's half-resolution image is the nearest downsample of its input.
    let input = Array3::from_shape_fn((3, 256, 320), |(c, y, x)| want[[0, c, y, x]]);
    let half = downsample_nearest2(&input);
    let want_half = npz.f32("half_res_ref_image");
    assert!(half.iter().zip(want_half.iter()).all(|(a, b)| a == b));
}

// ---- Epipoles ----

fn camera_at(rot: Rotation3<f64>, centre: Vector3<f64>) -> Camera {
    let k = Matrix3::new(300.0, 0.0, 160.0, 0.0, 310.0, 128.0, 0.0, 0.0, 1.0);
    let r = rot.into_inner();
    let t = -(r * centre);
    let mut e = Matrix4::identity();
    e.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    e.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
    Camera::new(k, e)
}

#[test]
fn epipole_at_infinity_for_sideways_translation() {
    let r = Rotation3::from_euler_angles(0.1, -0.2, 0.05);
    let a = camera_at(r, Vector3::zeros());
    // Translating along the camera's own x and y axes keeps the baseline parallel to the image.
    let dir = r.inverse() * Vector3::new(0.6, 0.8, 0.0);
    let b = camera_at(r, dir * 5.0);
    let p = half_res_epipoles(&a, &b);
    for e in [p.reference, p.source] {
        assert_eq!(e.w, 0.0, "{e:?}");
        assert!((e.x.hypot(e.y) - 1.0).abs() < 1e-12);
    }
    // Pixel axes of K: fx 300 and fy 310 scale the direction before normalising.
    let (ux, uy) = (0.6 * 150.0, 0.8 * 155.0);
    let n = f64::hypot(ux, uy);
    assert!((p.reference.x - ux / n).abs() < 1e-9 && (p.reference.y - uy / n).abs() < 1e-9);
}

#[test]
fn finite_epipole_is_the_projection_of_the_other_centre() {
    let a = camera_at(
        Rotation3::from_euler_angles(0.0, 0.1, 0.0),
        Vector3::new(0.0, 0.0, 0.0),
    );
    let b = camera_at(
        Rotation3::from_euler_angles(0.05, -0.3, 0.1),
        Vector3::new(2.0, 0.5, 1.0),
    );
    let p = half_res_epipoles(&a, &b);
    let (x, y, _) = a.scaled(0.5, 0.5).project(&b.center());
    assert_eq!(p.reference.w, 1.0);
    assert!((p.reference.x - x).abs() < 1e-9 && (p.reference.y - y).abs() < 1e-9);
    let (x, y, _) = b.scaled(0.5, 0.5).project(&a.center());
    assert!((p.source.x - x).abs() < 1e-9 && (p.source.y - y).abs() < 1e-9);
    // Small but non-zero depth of the other centre stays finite.
    let near = Epipole::from_homogeneous(Vector3::new(10.0, 5.0, 1e-6));
    assert_eq!(
        near,
        Epipole {
            x: 1e7,
            y: 5e6,
            w: 1.0
        }
    );
}

fn close(a: f64, b: f64, rel: f64) -> bool {
    (a - b).abs() <= rel * b.abs().max(1.0)
}

#[test]
fn fixture_epipoles() {
    let Some(npz) = fixture() else { return };
    let cams: Vec<Camera> = (0..3).map(|i| fixture_camera(&npz, i)).collect();
    for (pair, j) in [("pair1", 1), ("pair2", 2)] {
        let p = half_res_epipoles(&cams[0], &cams[j]);
        let r = npz.get(&format!("{pair}_ref_epipole"));
        let s = npz.get(&format!("{pair}_src_epipole"));
        // The published code intersects epipolar lines in f32: agreement to ~1e-6 relative.
        assert!(
            close(p.reference.x, r[0], 1e-5) && close(p.reference.y, r[1], 1e-5),
            "{pair} {p:?} {r}"
        );
        assert!(
            close(p.source.x, s[0], 1e-5) && close(p.source.y, s[1], 1e-5),
            "{pair} {p:?} {s}"
        );
    }

    // The same from the scene's own cam files scaled to the fixture's 320x256.
    let Some(root) = shared_file("data/dtu_scan24") else {
        return;
    };
    let scene = Scene::open_mvsnet(&root).unwrap();
    let views = npz.get("views");
    let cam = |i: usize| {
        scene.views[views[i] as usize]
            .camera
            .scaled(320.0 / 1600.0, 256.0 / 1200.0)
    };
    let k = npz.get("intrinsics");
    for r in 0..2 {
        for c in 0..3 {
            assert!(close(cam(0).k[(r, c)], k[[0, r, c]], 1e-6), "K[{r},{c}]");
        }
    }
    let p = half_res_epipoles(&cam(0), &cam(1));
    let r = npz.get("pair1_ref_epipole");
    assert!(
        close(p.reference.x, r[0], 1e-5) && close(p.reference.y, r[1], 1e-5),
        "{p:?} {r}"
    );
}

// ---- Cascade schedule ----

fn dtu_base() -> BaseRange {
    let r = DepthRange {
        min: 425.0,
        interval: 2.5,
        max: None,
        num: None,
    };
    BaseRange::from(&r, 192, 1.06).unwrap()
}

fn to2(a: &ArrayD<f32>) -> Array2<f32> {
    a.clone().into_dimensionality().unwrap()
}

fn max_ulps(a: &Array3<f32>, b: &ArrayD<f32>) -> u32 {
    assert_eq!(a.shape(), b.shape());
    a.iter()
        .zip(b.iter())
        .map(|(x, y)| (x.to_bits() as i64 - y.to_bits() as i64).unsigned_abs() as u32)
        .max()
        .unwrap()
}

#[test]
fn base_values_match_fixture() {
    let Some(npz) = fixture() else { return };
    let b = dtu_base();
    let want = npz.f32("depth_values");
    assert_eq!(b.values(), want.iter().copied().collect::<Vec<_>>());
    assert_eq!(b.max_f32(), 931.1488);
    for k in [0usize, 1, 100, 191] {
        assert!((want[[k]] as f64 - (425.0 + k as f64 * 2.65)).abs() < 2e-3);
    }
}

#[test]
fn stage_hypotheses_match_fixture() {
    let Some(npz) = fixture() else { return };
    let b = dtu_base();
    let (n, r) = (cascade::DTU_NUM_HYPOTHESES, cascade::DTU_INTERVAL_RATIOS);
    let s1 = cascade::stage_hypotheses(&b, 1, None, n[0], r[0], 256, 320).unwrap();
    assert_eq!(max_ulps(&s1, &npz.f32("stage1_depth_samples")), 0);
    let d1 = to2(&npz.f32("stage1_depth"));
    let s2 = cascade::stage_hypotheses(&b, 2, Some(d1.view()), n[1], r[1], 256, 320).unwrap();
    let u2 = max_ulps(&s2, &npz.f32("stage2_depth_samples"));
    let d2 = to2(&npz.f32("stage2_depth"));
    let s3 = cascade::stage_hypotheses(&b, 3, Some(d2.view()), n[2], r[2], 256, 320).unwrap();
    let u3 = max_ulps(&s3, &npz.f32("stage3_depth_samples"));
    assert!(u2 == 0 && u3 == 0, "stage 2: {u2} ulps, stage 3: {u3} ulps");
}

// ---- Warping ----

/// Straightforward warp: every (c, d, y, x) on its own, coordinates in f64, explicit corner checks.
fn naive_warp(src: &Array3<f32>, hyp: &Array3<f32>, m: &Matrix4<f64>) -> Vec<f32> {
    let (c, hs, ws) = src.dim();
    let (d, h, w) = hyp.dim();
    let mut out = vec![0f32; c * d * h * w];
    for ch in 0..c {
        for k in 0..d {
            for y in 0..h {
                for x in 0..w {
                    let dep = hyp[[k, y, x]] as f64;
                    let v = Vector3::new(x as f64, y as f64, 1.0);
                    let r = m.fixed_view::<3, 3>(0, 0) * v * dep + m.fixed_view::<3, 1>(0, 3);
                    let (px, py) = (r.x / (r.z + 1e-6), r.y / (r.z + 1e-6));
                    let (x0, y0) = (px.floor(), py.floor());
                    let mut acc = 0.0;
                    for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
                        let (cx, cy) = (x0 + dx, y0 + dy);
                        if cx >= 0.0 && cy >= 0.0 && cx < ws as f64 && cy < hs as f64 {
                            let wt = (1.0 - (px - cx).abs()) * (1.0 - (py - cy).abs());
                            acc += wt * src[[ch, cy as usize, cx as usize]] as f64;
                        }
                    }
                    out[((ch * d + k) * h + y) * w + x] = acc as f32;
                }
            }
        }
    }
    out
}

#[test]
fn warp_matches_naive_implementation() {
    let k = Matrix3::new(40.0, 0.0, 19.5, 0.0, 42.0, 15.0, 0.0, 0.0, 1.0);
    let mk = |rot: Rotation3<f64>, c: Vector3<f64>| {
        let mut cam = camera_at(rot, c);
        cam.k = k;
        cam
    };
    let rc = mk(
        Rotation3::from_euler_angles(0.02, 0.05, 0.0),
        Vector3::zeros(),
    );
    let sc = mk(
        Rotation3::from_euler_angles(-0.03, -0.1, 0.02),
        Vector3::new(0.6, 0.1, 0.05),
    );
    let m = sc.projection() * rc.projection().try_inverse().unwrap();
    // Smooth features so f32 vs f64 coordinates make no visible difference; source smaller than reference.
    let src = Array3::from_shape_fn((5, 30, 36), |(c, y, x)| {
        (x as f32 * 0.3 + c as f32).sin() + (y as f32 * 0.2).cos()
    });
    let mut rng = Lcg(3);
    let hyp = Array3::from_shape_fn((6, 31, 40), |(k, _, _)| {
        (3.0 + k as f64 * 0.7 + rng.next() * 0.5) as f32
    });
    let want = naive_warp(&src, &hyp, &m);
    let mut got = vec![f32::NAN; want.len()];
    warp::warp_source(src.view(), &m, hyp.view(), &mut got).unwrap();
    let mut max = 0.0f32;
    let mut nonzero = 0;
    for (a, b) in got.iter().zip(&want) {
        max = max.max((a - b).abs());
        nonzero += usize::from(*b != 0.0);
    }
    assert!(max < 1e-4, "max difference {max}");
    assert!(
        nonzero > want.len() / 2,
        "the test should sample mostly inside the source"
    );
    assert!(nonzero < want.len(), "and partly outside");
    // The matrix route and the camera route agree.
    let wm = WarpMatrix::new(&rc.projection(), &sc.projection()).unwrap();
    assert_eq!(wm, WarpMatrix::from_matrix(&m));
}

#[test]
fn warp_fronto_parallel_shift() {
    // Identical cameras, the source moved by baseline b along x: a plane at depth d appears shifted
    // by fx * b / d pixels to the left in the source.
    let (fx, b) = (50.0, 0.2);
    let k = Matrix3::new(fx, 0.0, 16.0, 0.0, fx, 12.0, 0.0, 0.0, 1.0);
    let reference = Camera::new(k, Matrix4::identity());
    let mut e = Matrix4::identity();
    e[(0, 3)] = -b;
    let source = Camera::new(k, e);
    let m = WarpMatrix::new(&reference.projection(), &source.projection()).unwrap();
    let (h, w) = (24, 32);
    let src = Array3::from_shape_fn((2, h, w), |(c, y, x)| (c * 1000 + y * 40 + x) as f32);
    // Shifts of 2 and 0.5 pixels.
    let depths = [fx * b / 2.0, fx * b / 0.5];
    let hyp = Array3::from_shape_fn((2, h, w), |(k, _, _)| depths[k] as f32);
    let out = warp::warp(src.view(), hyp.view(), &m).unwrap();
    for c in 0..2 {
        for y in 0..h {
            for x in 0..w {
                let v2 = out[[c, 0, y, x]];
                let want2 = if x >= 2 { src[[c, y, x - 2]] } else { 0.0 };
                assert!(
                    (v2 - want2).abs() < 2e-2,
                    "shift 2 at ({c},{y},{x}): {v2} vs {want2}"
                );
                let vh = out[[c, 1, y, x]];
                let want_h = if x >= 1 {
                    0.5 * (src[[c, y, x]] + src[[c, y, x - 1]])
                } else {
                    0.5 * src[[c, y, 0]]
                };
                assert!(
                    (vh - want_h).abs() < 2e-2,
                    "shift 0.5 at ({c},{y},{x}): {vh} vs {want_h}"
                );
            }
        }
    }
}
