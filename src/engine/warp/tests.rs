//! The fused kernels against the plain warp and the scalar reference, on every ISA here.

use ndarray::Array3;

use super::cost::{accumulate_cost_padded_with, accumulate_cost_slices_with};
use super::entropy::pair_entropy_with;
use super::*;
use crate::native::conv::SlabLayout;

#[test]
fn identity_warp_returns_the_source() {
    let id = Matrix4::identity();
    let m = WarpMatrix::new(&id, &id).unwrap();
    let src = Array3::from_shape_fn((3, 5, 7), |(c, y, x)| (c * 100 + y * 10 + x) as f32);
    let hyp = Array3::from_elem((2, 5, 7), 2.0f32);
    let out = warp(src.view(), hyp.view(), &m).unwrap();
    for ((c, _, y, x), v) in out.indexed_iter() {
        assert!((v - src[[c, y, x]]).abs() < 1e-3, "{c} {y} {x} {v}");
    }
}

#[test]
fn taps_outside_are_zero() {
    let id = Matrix4::identity();
    let m = WarpMatrix::new(&id, &id).unwrap();
    let src = Array3::from_elem((1, 4, 4), 1.0f32);
    // Shift by half a pixel beyond each border: the outside taps contribute nothing.
    let mut mm = m;
    mm.trans = [-0.5, 3.5, 0.0];
    let hyp = Array3::from_elem((1, 1, 1), 1.0f32);
    let out = warp(src.view(), hyp.view(), &mm).unwrap();
    assert!((out[[0, 0, 0, 0]] - 0.25).abs() < 1e-5);
    assert_eq!(taps(f32::NAN, 0.0, 4, 4).wt, [0.0; 4]);
    assert_eq!(taps(-1.0, 0.0, 4, 4).wt, [0.0; 4]);
}

#[test]
fn wrong_buffer_size_is_an_error() {
    let id = Matrix4::identity();
    let m = WarpMatrix::new(&id, &id).unwrap();
    let src = Array3::<f32>::zeros((2, 3, 3));
    let hyp = Array3::<f32>::ones((2, 3, 3));
    let mut out = vec![0f32; 5];
    assert!(warp_into(src.view(), hyp.view(), &m, &mut out).is_err());
}

/// Deterministic values in [-1, 1).
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 23) as f32) - 1.0
    }
}

/// Every instruction set this CPU runs, the scalar reference first.
fn isas() -> Vec<Isa> {
    let mut v = vec![Isa::Scalar];
    #[cfg(target_arch = "x86_64")]
    if Isa::detect() != Isa::Scalar {
        v.push(Isa::Avx2);
    }
    v
}

/// A source map, warp matrices that move samples across and beyond the image borders, and
/// hypotheses including near-zero and negative depths.
struct Case {
    srcs: Vec<PaddedPixels>,
    mats: Vec<WarpMatrix>,
    weights: Vec<Vec<f32>>,
    refp: Vec<f32>,
    hyp: Array3<f32>,
}

fn case(c: usize, d: usize, h: usize, w: usize, seed: u64) -> Case {
    let mut r = Lcg(seed);
    let (hs, ws) = (h + 3, w - 2);
    let srcs: Vec<PaddedPixels> = (0..5)
        .map(|_| {
            let a = Array3::from_shape_fn((c, hs, ws), |_| r.next());
            PaddedPixels::from_chw(a.view())
        })
        .collect();
    let mats = (0..5)
        .map(|_| WarpMatrix {
            rot: [
                [1.0 + 0.1 * r.next(), 0.1 * r.next(), 2.0 * r.next()],
                [0.1 * r.next(), 1.0 + 0.1 * r.next(), 2.0 * r.next()],
                [0.01 * r.next(), 0.01 * r.next(), 1.0 + 0.1 * r.next()],
            ],
            trans: [3.0 * r.next(), 3.0 * r.next(), 0.2 * r.next()],
        })
        .collect();
    let weights = (0..5).map(|_| (0..h * w * c).map(|_| r.next()).collect()).collect();
    let refp = (0..h * w * c).map(|_| r.next()).collect();
    let hyp = Array3::from_shape_fn((d, h, w), |(k, y, x)| match (k + 3 * y + x) % 17 {
        0 => 0.0,
        1 => -0.5,
        2 => 1e-7,
        _ => 1.0 + 0.5 * r.next(),
    });
    Case { srcs, mats, weights, refp, hyp }
}

fn assert_close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= 1e-5 * (1.0 + x.abs().max(y.abs())), "{what} [{i}]: {x} vs {y}");
    }
}

#[test]
fn entropy_kernels_match_the_scalar_reference() {
    for (c, d) in [(8, 8), (16, 5), (32, 12), (8, 3)] {
        for (h, w) in [(9, 13), (4, 16), (1, 7), (17, 31)] {
            let cs = case(c, d, h, w, (c * 1000 + d * 100 + h * 10 + w) as u64);
            let mut want = vec![0f32; h * w];
            pair_entropy_with(&cs.srcs[0], &cs.refp, &cs.mats[0], cs.hyp.view(), &mut want, Isa::Scalar)
                .unwrap();
            for isa in isas() {
                let mut got = vec![0f32; h * w];
                pair_entropy_with(&cs.srcs[0], &cs.refp, &cs.mats[0], cs.hyp.view(), &mut got, isa).unwrap();
                assert_close(&got, &want, &format!("entropy {isa:?} C={c} D={d} {h}x{w}"));
            }
        }
    }
}

#[test]
fn cost_kernels_match_the_scalar_reference() {
    for (c, d) in [(8, 8), (16, 5), (32, 3), (8, 2)] {
        for (h, w) in [(9, 13), (4, 16), (1, 7), (17, 31)] {
            let cs = case(c, d, h, w, (c * 1000 + d * 100 + h * 10 + w) as u64 + 7);
            let sources: Vec<CostSource<'_>> = (0..5)
                .map(|i| CostSource { src: &cs.srcs[i], m: cs.mats[i], weights: &cs.weights[i] })
                .collect();
            let n = d + 1;
            let mut want = vec![0f32; c * n * h * w];
            accumulate_cost_slices_with(&sources, cs.hyp.view(), 1..d, &mut want, n, 2, Isa::Scalar).unwrap();
            let layout = SlabLayout::new(c, n, h, w);
            let mut want_padded = vec![0f32; layout.len()];
            accumulate_cost_padded_with(
                &sources,
                cs.hyp.view(),
                1..d,
                &mut want_padded,
                layout,
                2,
                Isa::Scalar,
            )
            .unwrap();
            for isa in isas() {
                let what = format!("cost {isa:?} C={c} D={d} {h}x{w}");
                let mut got = vec![0f32; c * n * h * w];
                accumulate_cost_slices_with(&sources, cs.hyp.view(), 1..d, &mut got, n, 2, isa).unwrap();
                assert_close(&got, &want, &what);
                let mut got = vec![0f32; layout.len()];
                accumulate_cost_padded_with(&sources, cs.hyp.view(), 1..d, &mut got, layout, 2, isa).unwrap();
                assert_close(&got, &want_padded, &what);
            }
        }
    }
}

/// A stage-sized problem with a plausible two-view geometry.
fn stage_case(c: usize, d: usize, h: usize, w: usize, sources: usize) -> Case {
    let mut r = Lcg(5);
    let f = 1.8 * w as f64;
    let k = Matrix4::new(
        f,
        0.0,
        w as f64 / 2.0,
        0.0,
        0.0,
        f,
        h as f64 / 2.0,
        0.0,
        0.0,
        0.0,
        1.0,
        0.0,
        0.0,
        0.0,
        0.0,
        1.0,
    );
    let mats = (0..sources)
        .map(|i| {
            let a = 0.08 * (i as f64 + 1.0) * if i % 2 == 0 { 1.0 } else { -1.0 };
            let e = Matrix4::new(
                a.cos(),
                0.0,
                a.sin(),
                -600.0 * a.sin(),
                0.0,
                1.0,
                0.0,
                5.0,
                -a.sin(),
                0.0,
                a.cos(),
                600.0 * (1.0 - a.cos()),
                0.0,
                0.0,
                0.0,
                1.0,
            );
            WarpMatrix::new(&k, &(k * e)).unwrap()
        })
        .collect();
    let srcs = (0..sources)
        .map(|_| {
            let a = Array3::from_shape_fn((c, h, w), |_| r.next());
            PaddedPixels::from_chw(a.view())
        })
        .collect();
    let weights = (0..sources).map(|_| (0..h * w * c).map(|_| r.next()).collect()).collect();
    let refp = (0..h * w * c).map(|_| r.next()).collect();
    let span = if d > 16 { 510.0 } else { 40.0 };
    let hyp = Array3::from_shape_fn((d, h, w), |(k, y, x)| {
        let base = 600.0 + 100.0 * ((x as f32 / w as f32) * 3.0).sin() * ((y as f32 / h as f32) * 2.0).cos();
        let lo = if d > 16 { 425.0 } else { base - span / 2.0 };
        lo + span * k as f32 / (d - 1) as f32
    });
    Case { srcs, mats, weights, refp, hyp }
}

/// Timings of the kernels at the engine's stage sizes (640x512 input, 4 sources):
/// `cargo test --release --lib bench_warp_kernels -- --ignored --nocapture`.
#[test]
#[ignore]
fn bench_warp_kernels() {
    for (c, d, h, w) in [(32, 48, 64, 80), (16, 32, 128, 160), (8, 8, 256, 320)] {
        let cs = stage_case(c, d, h, w, 4);
        let sources: Vec<CostSource<'_>> =
            (0..4).map(|i| CostSource { src: &cs.srcs[i], m: cs.mats[i], weights: &cs.weights[i] }).collect();
        let layout = SlabLayout::new(c, d + 2, h, w);
        let mut slab = vec![0f32; layout.len()];
        let mut ent = vec![0f32; h * w];
        for isa in isas() {
            let reps = 5;
            let mut te = f64::INFINITY;
            let mut tc = f64::INFINITY;
            for _ in 0..reps {
                let t = std::time::Instant::now();
                for i in 0..4 {
                    pair_entropy_with(&cs.srcs[i], &cs.refp, &cs.mats[i], cs.hyp.view(), &mut ent, isa)
                        .unwrap();
                }
                te = te.min(t.elapsed().as_secs_f64());
                let t = std::time::Instant::now();
                accumulate_cost_padded_with(&sources, cs.hyp.view(), 0..d, &mut slab, layout, 1, isa)
                    .unwrap();
                tc = tc.min(t.elapsed().as_secs_f64());
            }
            println!("C={c:2} D={d:2} {w}x{h} {isa:?}: entropy {:.2} ms, cost {:.2} ms", te * 1e3, tc * 1e3);
        }
    }
}
