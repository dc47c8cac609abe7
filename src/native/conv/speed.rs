//! Timing of single convolutions (ignored; run by hand:
//! `cargo test --release --lib conv_speed -- --ignored --nocapture`; edit `CASES` for others). With
//! AVX512_BF16 the bf16 tiles run first, then AVX-512 and AVX2 fp32.

use super::*;

#[test]
#[ignore]
fn conv_speed() {
    // (input channels, output channels, kernel size, height, width, repetitions).
    const CASES: [(usize, usize, usize, usize, usize, usize); 6] = [
        (3, 11, 7, 256, 320, 10),
        (8, 11, 7, 256, 320, 10),
        (48, 16, 3, 64, 80, 40),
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
        let fp32 = ConvWeights::new(&wt, cout, c, ks, None).unwrap();
        let mut out = vec![0f32; cout * h * w];
        // The best of rounds alternating the levels (a shared host's speed drifts); bf16 first
        // where the CPU has AVX512_BF16.
        let mut runs: Vec<(String, Isa, ConvWeights)> = Isa::here()
            .into_iter()
            .filter(|i| i.is_vector())
            .map(|i| (i.to_string(), i, fp32.clone()))
            .collect();
        if let Some(cpu) = crate::native::Bf16::here() {
            runs.insert(0, ("bf16".into(), Isa::best(), fp32.clone().into_bf16(cpu)));
        }
        let mut best = vec![f64::INFINITY; runs.len()];
        for _ in 0..7 {
            for (k, (_, isa, weights)) in runs.iter().enumerate() {
                let (isa, weights) = (*isa, weights);
                let t = std::time::Instant::now();
                for _ in 0..reps {
                    let planes = (0..cout).map(|o| o * h * w).collect();
                    conv(
                        isa,
                        &p.input(-((ks as isize - 1) / 2)).unwrap(),
                        weights,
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
        for ((name, ..), s) in runs.iter().zip(&best) {
            eprint!("{name} {:.2} ms {:.1} GFLOP/s; ", s * 1e3, flop / s / 1e9);
        }
        eprintln!("{c}->{cout} k{ks} {h}x{w}: time ratio last/first {:.2}", best[runs.len() - 1] / best[0]);
    }
}
