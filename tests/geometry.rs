//! Geometry against independent implementations and the published model's fixture: resizing,
//! epipoles, the cascade schedule and homography warping.

mod common;

use cdsmvs::engine::cascade::{self, BaseRange};
use cdsmvs::engine::warp::{self, WarpMatrix};
use cdsmvs::geometry::camera::{Camera, DepthRange};
use cdsmvs::geometry::epipole::{half_res_epipoles, Epipole};
use cdsmvs::io::images::{downsample_nearest2, load_rgb, resize_bilinear};
use cdsmvs::Scene;
use common::{fixture_camera, shared_file, Npz};
use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};
use ndarray::{Array2, Array3, ArrayD};

const FIXTURE: &str = "fixtures/official/dtu_scan24_ref0_320x256_v3.npz";

fn fixture() -> Option<Npz> {
    shared_file(FIXTURE).map(|p| Npz::open(&p))
}

// ---- A tiny deterministic generator ----

struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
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
        ((1.0 - b) * ((1.0 - a) * v(y0, x0) + a * v(y0, x1)) + b * ((1.0 - a) * v(y1, x0) + a * v(y1, x1)))
            as f32
    })
}

#[test]
fn resize_matches_naive_implementation() {
    let mut rng = Lcg(7);
    let img = Array3::from_shape_fn((3, 37, 53), |_| rng.next() as f32);
    for (oh, ow) in [(37, 53), (12, 20), (64, 128), (25, 11), (1, 1), (74, 106)] {
        let a = resize_bilinear(&img, oh, ow).unwrap();
        let b = naive_resize(&img, oh, ow);
        let err = a.iter().zip(b.iter()).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(err < 2e-6, "{oh}x{ow}: {err}");
    }
}

#[test]
fn resize_of_dtu_image_matches_fixture_input() {
    let (Some(npz), Some(img)) = (fixture(), shared_file("data/dtu_scan24/images/00000000.jpg")) else {
        return;
    };
    let want = npz.f32("images");
    let img = load_rgb(&img).unwrap();
    assert_eq!(img.dim(), (3, 1200, 1600));
    let got = resize_bilinear(&img, 256, 320).unwrap();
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
    let half = downsample_nearest2(&input).unwrap();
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
    let a = camera_at(Rotation3::from_euler_angles(0.0, 0.1, 0.0), Vector3::new(0.0, 0.0, 0.0));
    let b = camera_at(Rotation3::from_euler_angles(0.05, -0.3, 0.1), Vector3::new(2.0, 0.5, 1.0));
    let p = half_res_epipoles(&a, &b);
    let (x, y, _) = a.scaled(0.5, 0.5).project(&b.center());
    assert_eq!(p.reference.w, 1.0);
    assert!((p.reference.x - x).abs() < 1e-9 && (p.reference.y - y).abs() < 1e-9);
    let (x, y, _) = b.scaled(0.5, 0.5).project(&a.center());
    assert!((p.source.x - x).abs() < 1e-9 && (p.source.y - y).abs() < 1e-9);
    // Small but non-zero depth of the other centre stays finite.
    let near = Epipole::from_homogeneous(Vector3::new(10.0, 5.0, 1e-6));
    assert_eq!(near, Epipole { x: 1e7, y: 5e6, w: 1.0 });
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
        assert!(close(p.reference.x, r[0], 1e-5) && close(p.reference.y, r[1], 1e-5), "{pair} {p:?} {r}");
        assert!(close(p.source.x, s[0], 1e-5) && close(p.source.y, s[1], 1e-5), "{pair} {p:?} {s}");
    }

    // The same from the scene's own cam files scaled to the fixture's 320x256.
    let Some(root) = shared_file("data/dtu_scan24") else {
        return;
    };
    let scene = Scene::open_mvsnet(&root).unwrap();
    let views = npz.get("views");
    let cam = |i: usize| scene.views[views[i] as usize].camera.scaled(320.0 / 1600.0, 256.0 / 1200.0);
    let k = npz.get("intrinsics");
    for r in 0..2 {
        for c in 0..3 {
            assert!(close(cam(0).k[(r, c)], k[[0, r, c]], 1e-6), "K[{r},{c}]");
        }
    }
    let p = half_res_epipoles(&cam(0), &cam(1));
    let r = npz.get("pair1_ref_epipole");
    assert!(close(p.reference.x, r[0], 1e-5) && close(p.reference.y, r[1], 1e-5), "{p:?} {r}");
}

// ---- Cascade schedule ----

fn dtu_base() -> BaseRange {
    let r = DepthRange { min: 425.0, interval: 2.5, max: None, num: None };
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
    let rc = mk(Rotation3::from_euler_angles(0.02, 0.05, 0.0), Vector3::zeros());
    let sc = mk(Rotation3::from_euler_angles(-0.03, -0.1, 0.02), Vector3::new(0.6, 0.1, 0.05));
    let m = sc.projection() * rc.projection().try_inverse().unwrap();
    // Smooth features so f32 vs f64 coordinates make no visible difference; source smaller than reference.
    let src = Array3::from_shape_fn((5, 30, 36), |(c, y, x)| {
        (x as f32 * 0.3 + c as f32).sin() + (y as f32 * 0.2).cos()
    });
    let mut rng = Lcg(3);
    let hyp =
        Array3::from_shape_fn((6, 31, 40), |(k, _, _)| (3.0 + k as f64 * 0.7 + rng.next() * 0.5) as f32);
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
    assert!(nonzero > want.len() / 2, "the test should sample mostly inside the source");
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
                assert!((v2 - want2).abs() < 2e-2, "shift 2 at ({c},{y},{x}): {v2} vs {want2}");
                let vh = out[[c, 1, y, x]];
                let want_h =
                    if x >= 1 { 0.5 * (src[[c, y, x]] + src[[c, y, x - 1]]) } else { 0.5 * src[[c, y, 0]] };
                assert!((vh - want_h).abs() < 2e-2, "shift 0.5 at ({c},{y},{x}): {vh} vs {want_h}");
            }
        }
    }
}
