use super::*;

fn random(n: usize, state: &mut u32) -> Vec<f32> {
    (0..n)
        .map(|_| {
            *state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (*state >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        })
        .collect()
}

/// `x` `[cin][d][h][w]` with a zero border of 1 on every side.
fn padded(x: &[f32], cin: usize, (d, h, w): (usize, usize, usize)) -> Vec<f32> {
    let mut p = vec![0f32; cin * (d + 2) * (h + 2) * (w + 2)];
    for ci in 0..cin {
        for s in 0..d {
            for y in 0..h {
                let o = ((ci * (d + 2) + s + 1) * (h + 2) + y + 1) * (w + 2) + 1;
                p[o..o + w].copy_from_slice(&x[((ci * d + s) * h + y) * w..][..w]);
            }
        }
    }
    p
}

/// The convolution in f64 (zero padding 1).
fn reference(
    x: &[f32],
    cin: usize,
    dims: (usize, usize, usize),
    wt: &[f32],
    b: &[f32],
    relu: bool,
) -> Vec<f64> {
    let (d, h, w) = dims;
    let p = padded(x, cin, dims);
    let at = |ci: usize, s: usize, y: usize, xx: usize| {
        f64::from(p[((ci * (d + 2) + s) * (h + 2) + y) * (w + 2) + xx])
    };
    let cout = b.len();
    let mut out = vec![0f64; cout * d * h * w];
    for co in 0..cout {
        for s in 0..d {
            for y in 0..h {
                for xx in 0..w {
                    let mut acc = f64::from(b[co]);
                    for ci in 0..cin {
                        for t in 0..27 {
                            acc += f64::from(wt[(co * cin + ci) * 27 + t])
                                * at(ci, s + t / 9, y + (t / 3) % 3, xx + t % 3);
                        }
                    }
                    out[((co * d + s) * h + y) * w + xx] = if relu { acc.max(0.0) } else { acc };
                }
            }
        }
    }
    out
}

fn run(isa: Isa, x: &[f32], cin: usize, dims: (usize, usize, usize), wt: &Wino3) -> Vec<f32> {
    run_in(isa, x, cin, dims, wt, BAND_BYTES)
}

/// [`run`] with strips sized for `band_bytes`.
fn run_in(
    isa: Isa,
    x: &[f32],
    cin: usize,
    dims: (usize, usize, usize),
    wt: &Wino3,
    band_bytes: usize,
) -> Vec<f32> {
    let (d, h, w) = dims;
    let p = padded(x, cin, dims);
    let src_at = move |ci: usize, s: usize, y: usize| Some(((ci * (d + 2) + s) * (h + 2) + y) * (w + 2));
    let src = Source { data: &p, at: &src_at };
    // Output rows `w + 3` apart, so a write past a row's end would show.
    let ws = w + 3;
    let mut out = vec![f32::NAN; wt.cout * d * h * ws];
    let out_at = move |co: usize, s: usize, y: usize| ((co * d + s) * h + y) * ws;
    conv3_in(isa, &src, wt, dims, Sink { data: &mut out, at: &out_at }, band_bytes).unwrap();
    let mut dense = Vec::with_capacity(wt.cout * d * h * w);
    for row in out.chunks(ws) {
        assert!(row[w..].iter().all(|v| v.is_nan()), "wrote past a row");
        dense.extend_from_slice(&row[..w]);
    }
    dense
}

/// Every level against the f64 sum, and every level bit for bit the portable loop, on odd and
/// even sides, channel counts off the register blocks, one and several strips (across rows,
/// columns and depth pairs, down to strips of one tile row of 16 tiles), one thread or several.
#[test]
fn winograd3d_matches_the_definition_at_every_level() {
    let mut st = 7u32;
    for (cin, cout, dims, relu) in [
        (1, 1, (1, 1, 1), false),
        (3, 5, (3, 5, 7), true),
        (8, 16, (4, 6, 34), true),
        (16, 7, (5, 9, 40), false),
        (13, 17, (2, 3, 70), true),
        (64, 64, (2, 4, 80), true),
        (5, 6, (7, 11, 50), true),
    ] {
        let (d, h, w) = dims;
        let x = random(cin * d * h * w, &mut st);
        let wts = random(cout * cin * 27, &mut st);
        let b = random(cout, &mut st);
        let wt = Wino3::new(&wts, cout, cin, &b, relu).unwrap();
        let want = reference(&x, cin, dims, &wts, &b, relu);
        let portable = run(Isa::portable(), &x, cin, dims, &wt);
        let scale = (cin * 27) as f64;
        for (i, (g, r)) in portable.iter().zip(&want).enumerate() {
            assert!((f64::from(*g) - r).abs() < 2e-6 * scale, "{cin}->{cout} {dims:?} at {i}: {g} vs {r}");
        }
        for isa in Isa::here() {
            let got = run(isa, &x, cin, dims, &wt);
            assert!(
                got.iter().zip(&portable).all(|(a, b)| a.to_bits() == b.to_bits()),
                "{isa} differs from portable for {cin}->{cout} {dims:?}"
            );
            // One thread or several: the same bits.
            let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
            let serial = one.install(|| run(isa, &x, cin, dims, &wt));
            assert!(got.iter().zip(&serial).all(|(a, b)| a.to_bits() == b.to_bits()), "{isa} threads");
            // Narrow and shallow strips: each strip carries its kept slices through more depth
            // pairs from fewer rows and columns.
            let per_tile = 4 * (P * (cin + cout) + KEPT * cin);
            for band_bytes in [1, 40 * per_tile] {
                let (nt, nty) = band_shape(cin, cout, (dims.1, dims.2), band_bytes);
                assert!(nt >= TILE_ALIGN && nt % TILE_ALIGN == 0 && nty >= 1, "{nt}x{nty}");
                let narrow = run_in(isa, &x, cin, dims, &wt, band_bytes);
                assert!(
                    narrow.iter().zip(&portable).all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{isa} strips of {nty}x{nt} tiles differ for {cin}->{cout} {dims:?}"
                );
            }
        }
    }
}

#[test]
fn winograd3d_rejects_what_does_not_fit() {
    assert!(Wino3::new(&[0.0; 26], 1, 1, &[0.0], false).is_err());
    assert!(Wino3::new(&[0.0; 27], 1, 1, &[], false).is_err());
    let wt = Wino3::new(&[0.0; 27], 1, 1, &[0.0], false).unwrap();
    let data = vec![0f32; 10];
    let src = Source { data: &data, at: &|_, _, _| Some(5) };
    let mut out = vec![0f32; 64];
    let e =
        conv3(Isa::portable(), &src, &wt, (2, 2, 4), Sink { data: &mut out, at: &|_, s, y| (s * 2 + y) * 4 });
    assert!(e.is_err(), "input rows past the buffer");
    let src = Source { data: &data, at: &|_, _, _| None };
    let e = conv3(Isa::portable(), &src, &wt, (2, 2, 4), Sink { data: &mut out, at: &|_, _, y| y * 2 });
    assert!(e.is_err(), "overlapping output rows");
}
