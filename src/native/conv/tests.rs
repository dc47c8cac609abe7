//! The tiles against a direct definition, on every ISA here, and against each other.

use super::*;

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
            let mut out = vec![f32::NAN; cout * h * w];
            let planes: Vec<usize> = (0..cout).map(|o| o * h * w).collect();
            // Every tile kernel this CPU runs, in parallel, serially, and serially by bands of 2
            // rows from `input_from`.
            for (isa, mode) in Isa::here().into_iter().flat_map(|isa| [(isa, 0), (isa, 1), (isa, 2)]) {
                out.fill(f32::NAN);
                if mode < 2 {
                    let o = ConvOutput { data: &mut out, planes: planes.clone(), stride: w };
                    conv_with(isa, &p.input(first).unwrap(), &weights, h, w, o, mode == 0).unwrap();
                } else {
                    for y0 in (0..h).step_by(2) {
                        let bh = (h - y0).min(2);
                        let o = ConvOutput {
                            data: &mut out,
                            planes: planes.iter().map(|p| p + y0 * w).collect(),
                            stride: w,
                        };
                        conv_with(isa, &p.input_from(y0, first).unwrap(), &weights, bh, w, o, false).unwrap();
                    }
                }
                for (a, b) in out.iter().zip(&want) {
                    let b = if relu { b.max(0.0) } else { *b };
                    assert!(
                        (a - b).abs() < 1e-4,
                        "{c}->{cout} k{ks} {h}x{w} relu {relu} {isa} mode {mode}: {a} vs {b}"
                    );
                }
            }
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
