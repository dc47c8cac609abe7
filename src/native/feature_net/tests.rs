//! Banded dynamic convolutions against whole-map ones and instance norm's definition.

use super::dynamic::*;
use super::*;

fn layer(k: usize, cin: usize, cout: usize) -> DynLayer {
    let ks = [1, 3, 5];
    DynLayer {
        cout,
        merged: (0..k)
            .map(|i| {
                let w = vec![0.01f32; (cout + 3) * cin * ks[i] * ks[i]];
                ConvWeights::new(&w, cout + 3, cin, ks[i], None).unwrap()
            })
            .collect(),
        hidden_w: (0..4 * k).map(|i| 0.1 * i as f32 - 0.3).collect(),
        hidden_b: vec![0.1, -0.1, 0.2, 0.0],
        logits: (0..4 * if k == 2 { 1 } else { k }).map(|i| 0.3 * i as f32 - 1.0).collect(),
    }
}

/// Banded convolution of an input and the combination of whole precomputed branches (the
/// stem's path) give the same rows, NC and statistics, at sizes with partial bands and
/// vectors; and the statistics are instance norm's.
#[test]
fn banded_and_whole_branches_agree() {
    let pool = Pool::default();
    let cases = [(3, 3, 8, 20, 37), (2, 16, 16, 14, 18)];
    let mut first: Vec<Vec<f32>> = Vec::new();
    for (isa, (case, (k, cin, cout, h, w))) in
        Isa::here().into_iter().flat_map(|isa| cases.into_iter().enumerate().map(move |c| (isa, c)))
    {
        let l = layer(k, cin, cout);
        let mut x = Padded::zeros(cin, h, w, l.pad());
        x.rows_mut().for_each(|(i, y, row)| {
            row.iter_mut().enumerate().for_each(|(j, v)| *v = ((i + 3 * y + j) % 11) as f32 * 0.1 - 0.5)
        });
        let branches = l.branches(&x, isa, &pool).unwrap();
        let e = [7.0, -3.0, 1.0];
        let (y0, n0, s0) = dyn_rows(&l, Branches::Whole(&branches), h, w, e, 0, true, isa, &pool).unwrap();
        let (y1, n1, s1) = dyn_rows(&l, Branches::Of(&x), h, w, e, 0, true, isa, &pool).unwrap();
        assert_eq!(y0, y1, "K={k}: rows differ");
        // The vector levels agree bit for bit (the portable one within rounding, below).
        if isa.is_vector() {
            match first.get(case) {
                Some(f) => assert!(f == &y0, "{isa} K={k}: rows differ from the best level's"),
                None => first.push(y0.clone()),
            }
        }
        assert_eq!(n0, n1, "K={k}: NC differs");
        assert_eq!(s0, s1, "K={k}: statistics differ");
        for (o, &(mean, inv)) in s0.iter().enumerate() {
            let v: Vec<f64> = (0..h)
                .flat_map(|yy| &y0[(yy * cout + o) * w..(yy * cout + o + 1) * w])
                .map(|&v| f64::from(v))
                .collect();
            let m = v.iter().sum::<f64>() / v.len() as f64;
            let var = v.iter().map(|a| (a - m) * (a - m)).sum::<f64>() / v.len() as f64;
            assert!((f64::from(mean) - m).abs() < 1e-5 * (1.0 + m.abs()), "K={k} channel {o}: mean");
            let want = 1.0 / (var + 1e-5).sqrt();
            assert!((f64::from(inv) - want).abs() < 1e-4 * want, "K={k} channel {o}: 1/std");
        }
    }
}

#[test]
#[ignore]
fn dyn_layer_speed() {
    let pool = Pool::default();
    for (k, cin, cout, h, w, reps) in
        [(3, 8, 8, 256, 320, 10), (2, 8, 8, 256, 320, 10), (2, 16, 16, 128, 160, 20), (2, 32, 32, 64, 80, 40)]
    {
        let l = layer(k, cin, cout);
        let mut x = Padded::zeros(cin, h, w, l.pad());
        x.rows_mut().for_each(|(i, y, row)| {
            row.iter_mut().enumerate().for_each(|(j, v)| *v = ((i + 3 * y + j) % 11) as f32 * 0.1 - 0.5)
        });
        let isa = Isa::best();
        let branches = l.branches(&x, isa, &pool).unwrap();
        let mut times = [0f64; 2];
        for (i, t) in times.iter_mut().enumerate() {
            let start = std::time::Instant::now();
            for _ in 0..reps {
                let src = if i == 0 { Branches::Whole(&branches) } else { Branches::Of(&x) };
                let (y, nc, _) = dyn_rows(&l, src, h, w, [100.0, 50.0, 1.0], 0, false, isa, &pool).unwrap();
                pool.put(y);
                pool.put(nc);
            }
            *t = start.elapsed().as_secs_f64() / reps as f64 * 1e3;
        }
        eprintln!(
            "K={k} {cin}->{cout} {h}x{w}: combine {:.3} ms, convolve and combine {:.3} ms",
            times[0], times[1]
        );
    }
}
