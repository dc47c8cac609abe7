//! The tiles against a direct definition, on every ISA here.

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
            // Both tile kernels (CPUs without AVX-512 run the portable one), in parallel,
            // serially, and serially by bands of 2 rows from `input_from`.
            for (simd, mode) in [(true, 0), (false, 0), (true, 1), (true, 2), (false, 2)] {
                out.fill(f32::NAN);
                if mode < 2 {
                    let o = ConvOutput { data: &mut out, planes: planes.clone(), stride: w };
                    conv_with(&p.input(first).unwrap(), &weights, h, w, o, simd, mode == 0).unwrap();
                } else {
                    for y0 in (0..h).step_by(2) {
                        let bh = (h - y0).min(2);
                        let o = ConvOutput {
                            data: &mut out,
                            planes: planes.iter().map(|p| p + y0 * w).collect(),
                            stride: w,
                        };
                        conv_with(&p.input_from(y0, first).unwrap(), &weights, bh, w, o, simd, false)
                            .unwrap();
                    }
                }
                for (a, b) in out.iter().zip(&want) {
                    let b = if relu { b.max(0.0) } else { *b };
                    assert!(
                        (a - b).abs() < 1e-4,
                        "{c}->{cout} k{ks} {h}x{w} relu {relu} simd {simd} mode {mode}: {a} vs {b}"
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
        for simd in [true, false] {
            let mut out = vec![f32::NAN; cout * h * w];
            let o = ConvOutput { data: &mut out, planes: planes.clone(), stride: w };
            conv_with(&p.input(0).unwrap(), &weights, h, w, o, simd, true).unwrap();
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
                        assert!(
                            (f64::from(a) - s).abs() < 1e-4,
                            "{c}->{cout} {kh}x{kw} simd {simd}: {a} vs {s}"
                        );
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
    let r = conv(&q.input(-1).unwrap(), &w, 4, 4, ConvOutput { data: &mut out, planes: vec![4], stride: 4 });
    assert!(r.is_err(), "output past its buffer");
    // Two planes whose rows interleave (row stride 8, planes 4 apart) are disjoint; 2 apart
    // they overlap.
    let w2 = ConvWeights::new(&[0.0; 18], 2, 1, 3, None).unwrap();
    let mut out = vec![0f32; 32];
    let ok =
        conv(&q.input(-1).unwrap(), &w2, 4, 4, ConvOutput { data: &mut out, planes: vec![0, 4], stride: 8 });
    assert!(ok.is_ok());
    let bad =
        conv(&q.input(-1).unwrap(), &w2, 4, 4, ConvOutput { data: &mut out, planes: vec![0, 2], stride: 8 });
    assert!(bad.is_err(), "overlapping rows");
}
