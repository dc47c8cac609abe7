//! The tiles against a direct definition, on every ISA here, and against each other.

use super::*;
use crate::native::isa::Bf16;

#[allow(clippy::too_many_arguments)]
fn reference(
    x: &[f32],
    c: usize,
    h: usize,
    w: usize,
    wt: &[f32],
    cout: usize,
    ks: usize,
    first: isize,
) -> Vec<f32> {
    let mut out = vec![0f32; cout * h * w];
    for o in 0..cout {
        for y in 0..h {
            for xx in 0..w {
                let mut s = 0f64;
                for i in 0..c {
                    for ky in 0..ks {
                        for kx in 0..ks {
                            let yy = y as isize + ky as isize + first;
                            let xs = xx as isize + kx as isize + first;
                            if yy >= 0 && xs >= 0 && (yy as usize) < h && (xs as usize) < w {
                                s += (wt[((o * c + i) * ks + ky) * ks + kx]
                                    * x[(i * h + yy as usize) * w + xs as usize])
                                    as f64;
                            }
                        }
                    }
                }
                out[(o * h + y) * w + xx] = s as f32 + 0.25 * o as f32;
            }
        }
    }
    out
}

/// `weights` over `p` by every tile kernel this CPU runs: in parallel (mode 0), serially (1), and
/// serially by bands of `band` rows from `input_from` (2); `check` sees each output.
fn each_way(
    p: &Padded,
    first: isize,
    weights: &ConvWeights,
    (cout, h, w): (usize, usize, usize),
    band: usize,
    mut check: impl FnMut(Isa, usize, &[f32]),
) {
    let planes: Vec<usize> = (0..cout).map(|o| o * h * w).collect();
    for (isa, mode) in Isa::here().into_iter().flat_map(|isa| [(isa, 0), (isa, 1), (isa, 2)]) {
        let mut out = vec![f32::NAN; cout * h * w];
        if mode < 2 {
            let o = ConvOutput { data: &mut out, planes: planes.clone(), stride: w };
            conv_with(isa, &p.input(first).unwrap(), weights, h, w, o, mode == 0).unwrap();
        } else {
            for y0 in (0..h).step_by(band) {
                let bh = (h - y0).min(band);
                let o = ConvOutput {
                    data: &mut out,
                    planes: planes.iter().map(|p| p + y0 * w).collect(),
                    stride: w,
                };
                conv_with(isa, &p.input_from(y0, first).unwrap(), weights, bh, w, o, false).unwrap();
            }
        }
        check(isa, mode, &out);
    }
}

#[test]
fn conv_matches_a_direct_sum() {
    // 60 planes take two passes over the input (see `L1_LINES`).
    for &(c, cout, ks, h, w) in
        &[(3, 11, 7, 9, 37), (8, 19, 5, 6, 16), (2, 35, 1, 5, 3), (4, 8, 3, 1, 20), (60, 8, 3, 7, 21)]
    {
        let first = -((ks as isize - 1) / 2);
        let x: Vec<f32> = (0..c * h * w).map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0).collect();
        let wt: Vec<f32> = (0..cout * c * ks * ks).map(|i| ((i * 13 % 29) as f32 - 14.0) / 30.0).collect();
        let bias: Vec<f32> = (0..cout).map(|o| 0.25 * o as f32).collect();
        let mut p = Padded::zeros(c, h, w, (ks - 1) / 2);
        p.rows_mut().for_each(|(i, y, row)| row.copy_from_slice(&x[(i * h + y) * w..(i * h + y + 1) * w]));
        let want = reference(&x, c, h, w, &wt, cout, ks, first);
        for relu in [false, true] {
            let mut weights = ConvWeights::new(&wt, cout, c, ks, Some(&bias)).unwrap();
            weights.relu = relu;
            each_way(&p, first, &weights, (cout, h, w), 2, |isa, mode, out| {
                for (a, b) in out.iter().zip(&want) {
                    let b = if relu { b.max(0.0) } else { *b };
                    assert!(
                        (a - b).abs() < 1e-4,
                        "{c}->{cout} k{ks} {h}x{w} relu {relu} {isa} mode {mode}: {a} vs {b}"
                    );
                }
            });
        }
    }
}

#[test]
fn rectangular_kernels_match_a_direct_sum() {
    // Taps from the output pixel onwards (first tap 0, the far border only), as the head's
    // parity classes use them.
    for &(c, cout, kh, kw, h, w) in &[(16, 8, 1, 2, 5, 21), (32, 8, 2, 1, 7, 16), (5, 3, 2, 2, 4, 40)] {
        let x: Vec<f32> = (0..c * h * w).map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0).collect();
        let wt: Vec<f32> = (0..cout * c * kh * kw).map(|i| ((i * 13 % 29) as f32 - 14.0) / 30.0).collect();
        let mut p = Padded::zeros(c, h, w, 1);
        p.rows_mut().for_each(|(i, y, row)| row.copy_from_slice(&x[(i * h + y) * w..(i * h + y + 1) * w]));
        let weights = ConvWeights::rect(&wt, cout, c, (kh, kw), None).unwrap();
        let planes: Vec<usize> = (0..cout).map(|o| o * h * w).collect();
        for isa in Isa::here() {
            let mut out = vec![f32::NAN; cout * h * w];
            let o = ConvOutput { data: &mut out, planes: planes.clone(), stride: w };
            conv_with(isa, &p.input(0).unwrap(), &weights, h, w, o, true).unwrap();
            for o in 0..cout {
                for y in 0..h {
                    for xx in 0..w {
                        let mut s = 0f64;
                        for i in 0..c {
                            for ky in 0..kh {
                                for kx in 0..kw {
                                    if y + ky < h && xx + kx < w {
                                        s += f64::from(wt[((o * c + i) * kh + ky) * kw + kx])
                                            * f64::from(x[(i * h + y + ky) * w + xx + kx]);
                                    }
                                }
                            }
                        }
                        let a = out[(o * h + y) * w + xx];
                        assert!((f64::from(a) - s).abs() < 1e-4, "{c}->{cout} {kh}x{kw} {isa}: {a} vs {s}");
                    }
                }
            }
        }
    }
}

#[test]
fn slab_clearing_leaves_only_what_is_written_or_copied() {
    let l = SlabLayout::new(3, 5, 4, 7);
    for (written, keep) in [(1..4, 0), (2..5, 2), (2..2, 2), (0..5, 0)] {
        let mut buf = vec![f32::NAN; l.len()];
        l.clear_unwritten(&mut buf, written.clone(), keep);
        // What stays unset must be exactly the kept slices and the written interiors.
        let mut set = vec![false; l.len()];
        set[..keep * l.slice_len()].fill(true);
        for j in written.clone() {
            for ch in 0..3 {
                for y in 0..4 {
                    let o = l.offset(j, ch, y);
                    set[o..o + 7].fill(true);
                }
            }
        }
        for (i, (v, s)) in buf.iter().zip(&set).enumerate() {
            assert!(if *s { v.is_nan() } else { *v == 0.0 }, "{written:?} keep {keep}: value {i} is {v}");
        }
    }
}

#[test]
fn bad_shapes_are_errors() {
    assert!(ConvWeights::new(&[0.0; 10], 2, 1, 3, None).is_err());
    let p = Padded::zeros(1, 4, 4, 0);
    let w = ConvWeights::new(&[0.0; 9], 1, 1, 3, None).unwrap();
    let mut out = vec![0f32; 16];
    // taps reach past a zero-width border
    assert!(p.input(-1).is_err());
    let q = Padded::zeros(1, 4, 4, 1);
    let isa = Isa::best();
    let r =
        conv(isa, &q.input(-1).unwrap(), &w, 4, 4, ConvOutput { data: &mut out, planes: vec![4], stride: 4 });
    assert!(r.is_err(), "output past its buffer");
    // Two planes whose rows interleave (row stride 8, planes 4 apart) are disjoint; 2 apart
    // they overlap.
    let w2 = ConvWeights::new(&[0.0; 18], 2, 1, 3, None).unwrap();
    let mut out = vec![0f32; 32];
    let ok = conv(
        isa,
        &q.input(-1).unwrap(),
        &w2,
        4,
        4,
        ConvOutput { data: &mut out, planes: vec![0, 4], stride: 8 },
    );
    assert!(ok.is_ok());
    let bad = conv(
        isa,
        &q.input(-1).unwrap(),
        &w2,
        4,
        4,
        ConvOutput { data: &mut out, planes: vec![0, 2], stride: 8 },
    );
    assert!(bad.is_err(), "overlapping rows");
}

/// Every tile shape of the plan (1 to 12 channels on 2 to 4 rows), widths with partial 8- and
/// 16-lane vectors and several passes over the input planes, with and without ReLU.
fn tile_cases() -> Vec<(usize, usize, usize, usize, usize)> {
    let mut cases = Vec::new();
    for cout in 1..=24 {
        cases.push((3, cout, 3, 5, 29));
    }
    cases.extend([
        (60, 12, 3, 4, 9),
        (60, 7, 3, 9, 24),
        (17, 5, 1, 6, 8),
        (40, 3, 5, 3, 40),
        (2, 19, 7, 2, 1),
    ]);
    cases
}

fn run_tiles(isa: Isa, (c, cout, ks, h, w): (usize, usize, usize, usize, usize), relu: bool) -> Vec<f32> {
    let first = -((ks as isize - 1) / 2);
    let x: Vec<f32> = (0..c * h * w).map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0).collect();
    let wt: Vec<f32> = (0..cout * c * ks * ks).map(|i| ((i * 13 % 29) as f32 - 14.0) / 30.0).collect();
    let bias: Vec<f32> = (0..cout).map(|o| 0.25 * o as f32 - 1.0).collect();
    let mut p = Padded::zeros(c, h, w, (ks - 1) / 2);
    p.rows_mut().for_each(|(i, y, row)| row.copy_from_slice(&x[(i * h + y) * w..(i * h + y + 1) * w]));
    let mut weights = ConvWeights::new(&wt, cout, c, ks, Some(&bias)).unwrap();
    weights.relu = relu;
    // Output planes one row longer than the image, so a write past a plane shows.
    let mut out = vec![f32::NAN; cout * (h + 1) * w];
    let planes = (0..cout).map(|o| o * (h + 1) * w).collect();
    let o = ConvOutput { data: &mut out, planes, stride: w };
    conv_with(isa, &p.input(first).unwrap(), &weights, h, w, o, true).unwrap();
    out
}

/// The AVX2 tiles against the portable ones (within rounding: the portable tile does not fuse
/// its multiply-adds) and the AVX-512 ones (bit for bit: the same fused multiply-adds in the
/// same order), on every tile shape; nothing outside the output is written.
#[test]
fn avx2_tiles_match_portable_and_avx512() {
    let Ok(avx2) = crate::native::CpuLevel::Avx2.isa() else {
        eprintln!("no AVX2 + FMA here; the AVX2 tiles are not checked");
        return;
    };
    let avx512 = crate::native::CpuLevel::Avx512.isa().ok();
    for case in tile_cases() {
        for relu in [false, true] {
            let got = run_tiles(avx2, case, relu);
            let want = run_tiles(Isa::portable(), case, relu);
            let (_, cout, _, h, w) = case;
            for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                if (i / w) % (h + 1) == h {
                    assert!(a.is_nan(), "{case:?}: AVX2 wrote past plane {} at {i}", i / ((h + 1) * w));
                    continue;
                }
                assert!(
                    (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
                    "{case:?} relu {relu} value {i}: {a} vs {b}"
                );
            }
            if let Some(avx512) = avx512 {
                let exact = run_tiles(avx512, case, relu);
                let same = got.iter().zip(&exact).all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{case:?} relu {relu} ({cout} channels): AVX2 and AVX-512 tiles differ");
            }
        }
    }
}

/// `conv` of the pattern of [`run_tiles`] with weights rounded to bf16 and inputs rounded as the
/// tiles round them, summed in f64: the value and the sum of the terms' magnitudes per output.
fn bf16_reference(
    (c, cout, kh, kw, h, w): (usize, usize, usize, usize, usize, usize),
    x: &[f32],
    wt: &[f32],
    bias: &[f32],
) -> Vec<(f64, f64)> {
    let q = |v: f32| f64::from(from_bf16(to_bf16(v)));
    let (fy, fx) = (-((kh as isize - 1) / 2), -((kw as isize - 1) / 2));
    let mut out = Vec::with_capacity(cout * h * w);
    for o in 0..cout {
        for y in 0..h {
            for xx in 0..w {
                let (mut s, mut m) = (f64::from(bias[o]), f64::from(bias[o]).abs());
                for i in 0..c {
                    for ky in 0..kh {
                        for kx in 0..kw {
                            let (yy, xs) = (y as isize + ky as isize + fy, xx as isize + kx as isize + fx);
                            if yy >= 0 && xs >= 0 && (yy as usize) < h && (xs as usize) < w {
                                let t = q(wt[((o * c + i) * kh + ky) * kw + kx])
                                    * q(x[(i * h + yy as usize) * w + xs as usize]);
                                s += t;
                                m += t.abs();
                            }
                        }
                    }
                }
                out.push((s, m));
            }
        }
    }
    out
}

/// Tile shapes for the bf16 tiles: every group of the plan, odd and even plane counts, several
/// passes over the planes (with an odd last pass), kernels from 1x1 to 7x7 and rectangular ones.
fn bf16_cases() -> Vec<(usize, usize, usize, usize, usize, usize)> {
    let mut cases: Vec<_> = (1..=24).map(|cout| (3 + cout % 2, cout, 3, 3, 5, 29)).collect();
    cases.extend([
        (100, 12, 3, 3, 4, 9),
        (61, 5, 3, 3, 9, 24),
        (17, 5, 1, 1, 6, 8),
        (40, 3, 5, 5, 3, 40),
        (3, 11, 7, 7, 9, 37),
        (2, 19, 7, 7, 2, 1),
        (24, 16, 2, 2, 7, 21),
        (9, 8, 1, 2, 5, 33),
        (32, 8, 2, 1, 6, 16),
    ]);
    cases
}

/// Turns fp32 weights into bf16 ones (portable or AVX512_BF16).
type IntoBf16 = Box<dyn Fn(ConvWeights) -> ConvWeights>;

/// `conv` with bf16 weights `into` makes (the portable or the AVX512_BF16 tiles), with values
/// of both signs and magnitudes that bf16 rounds; also the inputs and weights.
#[allow(clippy::type_complexity)]
fn run_bf16(
    case: (usize, usize, usize, usize, usize, usize),
    relu: bool,
    parallel: bool,
    into: &dyn Fn(ConvWeights) -> ConvWeights,
) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
    let (c, cout, kh, kw, h, w) = case;
    let x: Vec<f32> = (0..c * h * w).map(|i| ((i * 37 % 101) as f32 - 50.3) / 47.1).collect();
    let wt: Vec<f32> = (0..cout * c * kh * kw).map(|i| ((i * 13 % 29) as f32 - 14.2) / 31.7).collect();
    let bias: Vec<f32> = (0..cout).map(|o| 0.25 * o as f32 - 1.0).collect();
    let pad = (kh.max(kw) - 1) / 2;
    let mut p = Padded::zeros(c, h, w, pad.max(1));
    p.rows_mut().for_each(|(i, y, row)| row.copy_from_slice(&x[(i * h + y) * w..(i * h + y + 1) * w]));
    let mut weights = into(ConvWeights::rect(&wt, cout, c, (kh, kw), Some(&bias)).unwrap());
    assert!(weights.is_bf16());
    weights.relu = relu;
    let mut out = vec![f32::NAN; cout * (h + 1) * w];
    let planes = (0..cout).map(|o| o * (h + 1) * w).collect();
    let o = ConvOutput { data: &mut out, planes, stride: w };
    // Square kernels centred; rectangular ones start at the output pixel, as the callers use them.
    let first = if kh == kw { -((kh as isize - 1) / 2) } else { 0 };
    conv_with(Isa::best(), &p.input(first).unwrap(), &weights, h, w, o, parallel).unwrap();
    (out, x, wt, bias)
}

/// The bf16 tiles (portable, and AVX512_BF16 where the CPU has it) against the bf16 reference
/// within fp32 accumulation's rounding, nothing written outside the output, the same bits in
/// parallel and serially; and within bf16's rounding of the fp32 result.
#[test]
fn bf16_tiles_match_a_bf16_reference() {
    let mut kinds: Vec<(&str, IntoBf16)> =
        vec![("portable", Box::new(|w: ConvWeights| w.into_bf16_portable(0)))];
    match Bf16::here() {
        Some(cpu) => kinds.push(("AVX512_BF16", Box::new(move |w: ConvWeights| w.into_bf16(cpu)))),
        None => eprintln!("no AVX512_BF16 here; only the portable bf16 tile is checked"),
    }
    for case in bf16_cases() {
        let (_, _, kh, kw, h, w) = case;
        // Rectangular kernels start at the output pixel: the reference's centring is wrong for them.
        let centred = kh == kw;
        for relu in [false, true] {
            for (name, into) in &kinds {
                let (got, x, wt, bias) = run_bf16(case, relu, true, into);
                let (serial, ..) = run_bf16(case, relu, false, into);
                assert!(
                    got.iter().zip(&serial).all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{name} {case:?}: parallel and serial runs differ"
                );
                if !centred {
                    continue;
                }
                let want = bf16_reference(case, &x, &wt, &bias);
                let fp32 = reference(&x, case.0, h, w, &wt, case.1, kh, -((kh as isize - 1) / 2));
                for (i, a) in got.iter().enumerate() {
                    let (o, rem) = (i / ((h + 1) * w), i % ((h + 1) * w));
                    if rem / w == h {
                        assert!(a.is_nan(), "{name} {case:?}: wrote past plane {o} at {i}");
                        continue;
                    }
                    let (s, m) = want[o * h * w + rem];
                    let s = if relu { s.max(0.0) } else { s };
                    let tol = 2e-6 * (1.0 + m);
                    assert!(
                        (f64::from(*a) - s).abs() <= tol,
                        "{name} {case:?} relu {relu} value {i}: {a} vs {s}"
                    );
                    // The fp32 reference (bias 0.25 o) differs by the bias and bf16's rounding.
                    let f = f64::from(fp32[o * h * w + rem]) - 0.25 * o as f64 + f64::from(bias[o]);
                    let f = if relu { f.max(0.0) } else { f };
                    assert!(
                        (f64::from(*a) - f).abs() <= 8e-3 * (1.0 + m),
                        "{name} {case:?}: {a} vs fp32 {f}"
                    );
                }
            }
        }
    }
}

/// Rectangular bf16 kernels (first tap at the output pixel) against their fp32 counterparts
/// within bf16 rounding, and the AVX512_BF16 tiles against the portable bf16 tile.
#[test]
fn bf16_rectangular_kernels_match_fp32() {
    for case in bf16_cases().into_iter().filter(|c| c.2 != c.3) {
        let (c, cout, kh, kw, h, w) = case;
        let (port, x, wt, bias) = run_bf16(case, false, true, &|w: ConvWeights| w.into_bf16_portable(0));
        let mut p = Padded::zeros(c, h, w, 1);
        p.rows_mut().for_each(|(i, y, row)| row.copy_from_slice(&x[(i * h + y) * w..(i * h + y + 1) * w]));
        let weights = ConvWeights::rect(&wt, cout, c, (kh, kw), Some(&bias)).unwrap();
        let mut fp = vec![f32::NAN; cout * (h + 1) * w];
        let planes = (0..cout).map(|o| o * (h + 1) * w).collect();
        conv_with(
            Isa::best(),
            &p.input(0).unwrap(),
            &weights,
            h,
            w,
            ConvOutput { data: &mut fp, planes, stride: w },
            true,
        )
        .unwrap();
        let scale = (c * kh * kw) as f32;
        for (a, b) in port.iter().zip(&fp) {
            assert!(
                a.is_nan() == b.is_nan() && (a.is_nan() || (a - b).abs() <= 8e-3 * scale),
                "{case:?}: {a} vs {b}"
            );
        }
        if let Some(cpu) = Bf16::here() {
            let (simd, ..) = run_bf16(case, false, true, &move |w: ConvWeights| w.into_bf16(cpu));
            for (a, b) in simd.iter().zip(&port) {
                assert!(
                    a.is_nan() == b.is_nan() && (a.is_nan() || (a - b).abs() <= 1e-5 * scale),
                    "{case:?}: {a} vs {b}"
                );
            }
        }
    }
}

#[test]
fn bf16_rounding_is_nearest_even() {
    assert_eq!(to_bf16(1.0), 0x3f80);
    // 1 + 2^-8 is a tie: to even (1.0); 1 + 3 * 2^-8 rounds up to 1 + 2^-6.
    assert_eq!(to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
    assert_eq!(to_bf16(1.0 + 3.0 / 256.0), 0x3f82);
    assert_eq!(to_bf16(-2.5), 0xc020);
    assert_eq!(to_bf16(1e-40), 0);
    assert_eq!(to_bf16(-1e-40), 0x8000);
    assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
    assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
    assert_eq!(from_bf16(to_bf16(f32::MAX)), f32::INFINITY);
}

/// Weights whose first channels stay fp32 (the feature network's curvature channels): those
/// channels are the fp32 tiles' bits at AVX-512 (the portable tile without it), the others the
/// bf16 tiles'.
#[test]
fn mixed_fp32_and_bf16_channels() {
    let fp32_level = if Bf16::here().is_some() { Isa::best() } else { Isa::portable() };
    for case in [(3, 11, 7, 7, 9, 37), (16, 19, 3, 3, 6, 20), (8, 4, 5, 5, 5, 17)] {
        let (_, cout, _, _, h, w) = case;
        let plane = (h + 1) * w;
        let into: IntoBf16 = match Bf16::here() {
            Some(cpu) => Box::new(move |w: ConvWeights| {
                let mut w = w;
                w.use_bf16(cpu, 3);
                w
            }),
            None => Box::new(|w: ConvWeights| w.into_bf16_portable(3)),
        };
        let (mixed, x, wt, bias) = run_bf16(case, true, true, &into);
        let all_bf16: IntoBf16 = match Bf16::here() {
            Some(cpu) => Box::new(move |w: ConvWeights| w.into_bf16(cpu)),
            None => Box::new(|w: ConvWeights| w.into_bf16_portable(0)),
        };
        let (bf16, ..) = run_bf16(case, true, true, &all_bf16);
        // The same convolution in fp32 at the level the mixed weights' fp32 groups run.
        let (c, _, k, _, _, _) = case;
        let mut p = Padded::zeros(c, h, w, (k - 1) / 2);
        p.rows_mut().for_each(|(i, y, row)| row.copy_from_slice(&x[(i * h + y) * w..(i * h + y + 1) * w]));
        let weights = ConvWeights::new(&wt, cout, c, k, Some(&bias)).unwrap().with_relu();
        let mut fp = vec![f32::NAN; cout * plane];
        let planes = (0..cout).map(|o| o * plane).collect();
        let first = -((k as isize - 1) / 2);
        let o = ConvOutput { data: &mut fp, planes, stride: w };
        conv_with(fp32_level, &p.input(first).unwrap(), &weights, h, w, o, true).unwrap();
        let bits = |v: &[f32]| v.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&mixed[..3 * plane]), bits(&fp[..3 * plane]), "{case:?}: fp32 channels");
        assert_eq!(bits(&mixed[3 * plane..]), bits(&bf16[3 * plane..]), "{case:?}: bf16 channels");
        assert_ne!(bits(&mixed[3 * plane..]), bits(&fp[3 * plane..]), "{case:?}: bf16 channels are fp32's");
    }
}

/// The fast (Winograd) form against the direct sum: every ISA here, in parallel, serially and
/// by bands of rows, each kernel size the network has; AVX2 and AVX-512 equal bit for bit, and
/// run to run.
#[test]
fn fast_conv_matches_a_direct_sum() {
    for &(c, cout, ks, h, w, m) in &[
        (3, 11, 7, 9, 37, 4),
        (8, 19, 5, 6, 16, 4),
        (8, 11, 3, 13, 21, 4),
        (60, 8, 3, 7, 21, 2),
        (4, 8, 3, 1, 20, 6),
        (3, 11, 11, 10, 23, 2),
        (5, 7, 2, 9, 18, 4),
    ] {
        let first = -((ks as isize - 1) / 2);
        let x: Vec<f32> = (0..c * h * w).map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0).collect();
        let wt: Vec<f32> = (0..cout * c * ks * ks).map(|i| ((i * 13 % 29) as f32 - 14.0) / 30.0).collect();
        let bias: Vec<f32> = (0..cout).map(|o| 0.25 * o as f32).collect();
        let mut p = Padded::zeros(c, h, w, ks / 2);
        p.rows_mut().for_each(|(i, y, row)| row.copy_from_slice(&x[(i * h + y) * w..(i * h + y + 1) * w]));
        let want = reference(&x, c, h, w, &wt, cout, ks, first);
        for relu in [false, true] {
            let mut weights = ConvWeights::new(&wt, cout, c, ks, Some(&bias)).unwrap();
            weights.relu = relu;
            weights.use_fast(m).unwrap();
            assert_eq!(weights.fast_rows(), m);
            let mut vector: Option<Vec<f32>> = None;
            // Bands of 4 rows: tiles restart at each band, as `dyn_rows` calls them.
            each_way(&p, first, &weights, (cout, h, w), 4, |isa, mode, out| {
                for (a, b) in out.iter().zip(&want) {
                    let b = if relu { b.max(0.0) } else { *b };
                    assert!(
                        (a - b).abs() < 2e-4 * (1.0 + b.abs()),
                        "fast F({m},{ks}) {c}->{cout} {h}x{w} relu {relu} {isa} mode {mode}: {a} vs {b}"
                    );
                }
                if isa.is_vector() && mode < 2 {
                    match &vector {
                        None => vector = Some(out.to_vec()),
                        Some(v) => assert!(
                            v.iter().zip(out).all(|(a, b)| a.to_bits() == b.to_bits()),
                            "fast F({m},{ks}) {c}->{cout}: {isa} mode {mode} differs in bits from the first vector run"
                        ),
                    }
                }
            });
        }
    }
}

#[test]
fn fast_forms_only_for_what_the_transforms_cover() {
    let wt = vec![0.5f32; 2 * 3 * 9];
    let mut w = ConvWeights::new(&wt, 2, 3, 3, None).unwrap();
    assert!(w.use_fast(MAX_FAST_ROWS + 1).is_err());
    let mut one = ConvWeights::new(&wt[..6], 2, 3, 1, None).unwrap();
    assert!(one.use_fast(4).is_err());
    w.use_fast(4).unwrap();
    w.use_fast(0).unwrap();
    assert_eq!(w.fast_rows(), 0);
}
