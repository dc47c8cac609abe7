//! Timing of single convolutions (ignored; run by hand:
//! `cargo test --release --lib conv_speed -- --ignored --nocapture`; edit `CASES` for others). With
//! AVX512_BF16 the bf16 tiles run first, then AVX-512 and AVX2 fp32.

use super::*;

#[test]
#[ignore]
fn conv_speed() {
    // (input channels, output channels, kernel size, height, width, repetitions).
    // The feature network's branches and the U-Nets' stride-1 layers at 640x512 (one slice).
    const CASES: [(usize, usize, usize, usize, usize, usize); 15] = [
        (3, 11, 3, 256, 320, 10),
        (3, 11, 7, 256, 320, 10),
        (3, 11, 11, 256, 320, 5),
        (8, 11, 3, 256, 320, 10),
        (8, 11, 5, 256, 320, 10),
        (8, 11, 7, 256, 320, 10),
        (16, 19, 3, 128, 160, 20),
        (16, 19, 5, 128, 160, 20),
        (32, 35, 3, 64, 80, 40),
        (24, 8, 3, 256, 320, 10),
        (48, 8, 3, 128, 160, 20),
        (96, 8, 3, 64, 80, 40),
        (48, 16, 3, 128, 160, 20),
        (96, 32, 3, 64, 80, 40),
        (192, 64, 3, 32, 40, 40),
    ];

    for &(c, cout, ks, h, w, reps) in &CASES {
        let mut p = Padded::zeros(c, h, w, ks / 2);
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
        // The fast forms at each vector level, beside its direct tiles.
        for isa in Isa::here().into_iter().filter(|i| i.is_vector()) {
            for m in [4, 6] {
                let mut f = fp32.clone();
                if ks > 1 && f.use_fast(m).is_ok() {
                    runs.push((format!("{isa} F({m},{ks})"), isa, f));
                }
            }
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
        // Speed-ups against the direct tiles of the same level; GFLOP/s of the direct sum's count.
        for ((name, isa, _), s) in runs.iter().zip(&best) {
            let direct = runs.iter().position(|(n, ..)| *n == isa.to_string()).map_or(1.0, |k| best[k]);
            eprint!("{name} {:.2} ms {:.1} GFLOP/s x{:.2}; ", s * 1e3, flop / s / 1e9, direct / s);
        }
        eprintln!("{c}->{cout} k{ks} {h}x{w}");
    }
}

/// Each fast form's own error against the direct tiles on random data (ignored; run by hand:
/// `cargo test --release --lib fast_conv_error -- --ignored --nocapture`): inputs uniform in
/// [-1, 1], weights uniform in +-1/sqrt(fan-in), the shapes of the network's layers at 640x512
/// (cut to 64 rows); max |fast - direct| and that relative to the outputs' largest magnitude.
#[test]
#[ignore]
fn fast_conv_error() {
    let mut st = 7u32;
    let mut rnd = move || {
        st = st.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        (st >> 8) as f32 / (1u32 << 23) as f32 - 1.0
    };
    // (label, input planes, output channels, kernel size, width, m).
    let cases: [(&str, usize, usize, usize, usize, usize); 13] = [
        ("conv00 7x7", 3, 11, 7, 320, 6),
        ("conv00 11x11", 3, 11, 11, 320, 4),
        ("conv01 5x5", 8, 11, 5, 320, 4),
        ("conv01 7x7", 8, 11, 7, 320, 6),
        ("conv10/11 5x5", 16, 19, 5, 160, 6),
        ("conv20/21, out1 3x3", 32, 35, 3, 80, 6),
        ("U-Net conv4", 96, 32, 3, 80, 4),
        ("U-Net conv6", 192, 64, 3, 40, 4),
        ("(direct) conv01 3x3", 8, 11, 3, 320, 4),
        ("(direct) out3 3x3", 8, 11, 3, 320, 4),
        ("(direct) U-Net conv2", 48, 16, 3, 160, 4),
        ("(direct) U-Net conv0 stage 3", 24, 8, 3, 320, 4),
        ("(direct) U-Net conv0 stage 1", 96, 8, 3, 80, 4),
    ];
    let h = 64;
    for (label, c, cout, ks, w, m) in cases {
        let mut p = Padded::zeros(c, h, w, ks / 2);
        p.rows_mut().for_each(|(_, _, row)| row.iter_mut().for_each(|v| *v = 0.0));
        let vals: Vec<f32> = (0..c * h * w).map(|_| rnd()).collect();
        p.rows_mut().for_each(|(i, y, row)| row.copy_from_slice(&vals[(i * h + y) * w..][..w]));
        let scale = 1.0 / ((c * ks * ks) as f32).sqrt();
        let wt: Vec<f32> = (0..cout * c * ks * ks).map(|_| rnd() * scale).collect();
        let direct = ConvWeights::new(&wt, cout, c, ks, None).unwrap();
        let mut fast = direct.clone();
        fast.use_fast(m).unwrap();
        let run = |weights: &ConvWeights| {
            let mut out = vec![0f32; cout * h * w];
            let planes = (0..cout).map(|o| o * h * w).collect();
            let o = ConvOutput { data: &mut out, planes, stride: w };
            conv(Isa::best(), &p.input(-((ks as isize - 1) / 2)).unwrap(), weights, h, w, o).unwrap();
            out
        };
        let (a, b) = (run(&direct), run(&fast));
        let big = a.iter().fold(0f32, |m, v| m.max(v.abs()));
        let err = a.iter().zip(&b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
        let rms = (a.iter().zip(&b).map(|(x, y)| f64::from(x - y).powi(2)).sum::<f64>()
            / a.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>())
        .sqrt();
        eprintln!(
            "{label} F({m},{ks}): max {err:.2e}, max relative {:.2e}, rms relative {rms:.2e}",
            err / big
        );
    }
}
