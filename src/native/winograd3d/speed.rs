//! Time per phase of whole layers, strip after strip as `conv3` runs them, on one thread, for
//! several strip budgets (ignored; run by hand:
//! `cargo test --release --lib winograd3d_speed -- --ignored --nocapture`): the U-Nets' layers
//! at 640x512, best of rounds alternating the levels.

use super::*;

#[test]
#[ignore]
fn winograd3d_speed() {
    // (cin, cout, d, h, w) of conv0 (stage 3 and 1), conv2, conv4, conv6 at stage 3, conv2 at stage 1.
    for (cin, cout, d, h, w) in [
        (8, 8, 8, 512, 640),
        (32, 8, 48, 128, 160),
        (16, 16, 4, 256, 320),
        (32, 32, 2, 128, 160),
        (64, 64, 1, 64, 80),
        (16, 16, 24, 64, 80),
    ] {
        let wt = Wino3::new(&vec![0.01; cout * cin * 27], cout, cin, &vec![0.0; cout], true).unwrap();
        let x: Vec<f32> = (0..cin * (d + 2) * (h + 2) * (w + 2)).map(|i| (i % 7) as f32).collect();
        let at = move |ci: usize, s: usize, y: usize| Some(((ci * (d + 2) + s) * (h + 2) + y) * (w + 2));
        let src = Source { data: &x, at: &at };
        let tiles_x = w.div_ceil(2).div_ceil(TILE_ALIGN) * TILE_ALIGN;
        for band_bytes in [BAND_BYTES, 1 << 20, 512 << 10] {
            let (nt, nty) = band_shape(cin, cout, (h, w), band_bytes);
            let t = nty * nt;
            let mut v = vec![0f32; P * cin * t];
            let mut m = vec![0f32; P * cout * t];
            let mut kept = vec![0f32; KEPT * cin * t];
            let mut scratch = vec![0f32; scratch_len(Band { zb: 0, ty0: 0, nty, tx0: 0, nt })];
            let strips = strips_of((h, w), (nt, nty));
            for isa in Isa::here().into_iter().filter(|i| i.is_vector()) {
                let mut best = [f64::INFINITY; 3];
                for _ in 0..5 {
                    let mut round = [0f64; 3];
                    for (&strip, zb) in strips.iter().flat_map(|s| (0..d.div_ceil(2)).map(move |zb| (s, zb)))
                    {
                        let b = Band { zb, ..strip };
                        let t = b.nty * b.nt;
                        let t0 = std::time::Instant::now();
                        levels::input(isa, &src, b, (d, h, w), cin, &mut v, &mut kept, &mut scratch);
                        let t1 = t0.elapsed().as_secs_f64();
                        products(isa, &wt, &v, &mut m, t);
                        let t2 = t0.elapsed().as_secs_f64();
                        levels::output(isa, &m, &wt, b, (d, h, w), &mut scratch, &|_, _, _, vals| {
                            std::hint::black_box(vals);
                        });
                        let t3 = t0.elapsed().as_secs_f64();
                        for (r, v) in round.iter_mut().zip([t1, t2 - t1, t3 - t2]) {
                            *r += v;
                        }
                    }
                    for (bst, r) in best.iter_mut().zip(round) {
                        *bst = bst.min(r);
                    }
                }
                // Direct: 27 * cin * cout FMAs per output at 2 x LANES per cycle is the bound.
                let macs = (P * cin * cout * h.div_ceil(2) * tiles_x * d.div_ceil(2)) as f64;
                eprintln!(
                "{isa} {cin}->{cout} {d}x{h}x{w}: {} KiB strips of {nty}x{nt} tiles; per layer on one thread: input {:.1} gemm {:.1} ({:.1} GFMA/s) output {:.1} ms",
                band_bytes >> 10,
                best[0] * 1e3,
                best[1] * 1e3,
                macs / best[1] * 1e-9,
                best[2] * 1e3
            );
            }
        }
    }
}
