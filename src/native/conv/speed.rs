//! Timing of single convolutions (ignored; run by hand:
//! `cargo test --release --lib conv_speed -- --ignored --nocapture`; edit `CASES` for others).

use super::*;

#[test]
#[ignore]
fn conv_speed() {
    // (input channels, output channels, kernel size, height, width, repetitions).
    const CASES: [(usize, usize, usize, usize, usize, usize); 4] = [
        (8, 11, 7, 256, 320, 10),
        (16, 19, 5, 128, 160, 20),
        (48, 8, 3, 128, 160, 20),
        (96, 8, 3, 64, 80, 40),
    ];
    for &(c, cout, ks, h, w, reps) in &CASES {
        let mut p = Padded::zeros(c, h, w, (ks - 1) / 2);
        p.rows_mut().for_each(|(i, y, row)| {
            row.iter_mut().enumerate().for_each(|(x, v)| *v = ((i + y + x) % 7) as f32)
        });
        let wt = vec![0.01f32; cout * c * ks * ks];
        let weights = ConvWeights::new(&wt, cout, c, ks, None).unwrap();
        let mut out = vec![0f32; cout * h * w];
        // The best of rounds alternating the levels (a shared host's speed drifts).
        let isas: Vec<Isa> = Isa::here().into_iter().filter(|i| i.is_vector()).collect();
        let mut best = vec![f64::INFINITY; isas.len()];
        for _ in 0..7 {
            for (k, &isa) in isas.iter().enumerate() {
                let t = std::time::Instant::now();
                for _ in 0..reps {
                    let planes = (0..cout).map(|o| o * h * w).collect();
                    conv(
                        isa,
                        &p.input(-((ks as isize - 1) / 2)).unwrap(),
                        &weights,
                        h,
                        w,
                        ConvOutput { data: &mut out, planes, stride: w },
                    )
                    .unwrap();
                }
                best[k] = best[k].min(t.elapsed().as_secs_f64() / reps as f64);
            }
        }
        let flop = 2.0 * (c * cout * ks * ks * h * w) as f64;
        for (isa, s) in isas.iter().zip(&best) {
            eprint!("{isa} {:.2} ms {:.1} GFLOP/s; ", s * 1e3, flop / s / 1e9);
        }
        eprintln!("{c}->{cout} k{ks} {h}x{w}: time ratio {:.2}", best[isas.len() - 1] / best[0]);
    }
}
