//! The end of each stage's 3D U-Net, after the `stageN_cost_rest` graph: `conv11` (a stride-2
//! transposed convolution, 16 -> 8 channels) with its batch norm and ReLU, the skip connection
//! from `conv0` and `prob` (8 -> 1, 3x3x3).
//!
//! With AVX-512 or AVX2 both convolutions run as [`conv::conv`] over planes: the transposed
//! convolution splits into eight output parity classes, each a 2D convolution of one or two
//! coarse slices with 1x1 to 2x2 taps; `prob` takes its three depth taps as 24 input planes
//! ([`prob`]). Elsewhere the voxel-major kernels of [`portable`] run.

mod portable;
#[cfg(target_arch = "x86_64")]
mod prob;

use rayon::prelude::*;

use crate::engine::buffers::Pool;
use crate::error::{Error, Result};
use crate::native::conv::{self, ConvInput, ConvOutput, ConvWeights, Padded};
use crate::native::isa::Level;
use crate::native::Isa;

/// Weights of the head, from the body graph's `head` output (see `CostRestGraph` in the export).
pub(crate) struct HeadWeights {
    /// Per parity class `pd * 4 + ph * 2 + pw`: the transposed convolution with the batch norm's
    /// scale folded in, its shift as bias, and the ReLU.
    classes: Vec<ConvWeights>,
    /// `prob` over planes `[channel][depth tap]`.
    prob: ConvWeights,
    /// `prob` as `[channel][kd][kh][kw]`.
    prob_flat: [f32; 216],
    portable: portable::Weights,
}

pub(crate) const HEAD_LEN: usize = 16 * 8 * 27 + 8 + 8 + 8 * 27;

impl HeadWeights {
    pub(crate) fn from_flat(h: &[f32]) -> Result<Self> {
        if h.len() != HEAD_LEN {
            return Err(Error::Model(format!(
                "cost body graph's head holds {} values, expected {HEAD_LEN}",
                h.len()
            )));
        }
        let n1 = 16 * 8 * 27;
        let (scale, shift) = (&h[n1..n1 + 8], &h[n1 + 8..n1 + 16]);
        let classes = transposed_classes(&h[..n1], scale, shift, 16)?;
        let prob = ConvWeights::new(&h[n1 + 16..], 1, 24, 3, None)?;
        let mut prob_flat = [0f32; 216];
        prob_flat.copy_from_slice(&h[n1 + 16..]);
        Ok(Self { classes, prob, prob_flat, portable: portable::Weights::from_flat(h) })
    }

    /// Runs `conv11` (the parity classes) in bf16; `prob` stays fp32.
    pub(crate) fn use_bf16(&mut self, cpu: crate::native::Bf16) {
        self.classes.iter_mut().for_each(|w| w.use_bf16(cpu, 0));
    }
}

/// Per output parity: the (input offset, kernel index) taps of a stride-2, padding-1,
/// output-padding-1 transposed convolution with kernel 3 along one axis.
const TAPS: [&[(usize, usize)]; 2] = [&[(0, 1)], &[(0, 2), (1, 0)]];

/// Per output parity class `pd * 4 + ph * 2 + pw` of a stride-2 transposed convolution (kernel
/// 3, padding 1, output padding 1) from `cin` channels, weights `[cin][cout][3][3][3]` scaled per
/// output channel by `scale` (`cout` values): a 2D convolution over the planes `(depth tap,
/// channel)` of one or two input slices with 1x1 to 2x2 taps, bias `shift` and a ReLU.
pub(crate) fn transposed_classes(
    w: &[f32],
    scale: &[f32],
    shift: &[f32],
    cin: usize,
) -> Result<Vec<ConvWeights>> {
    let cout = scale.len();
    if w.len() != cin * cout * 27 || shift.len() != cout {
        return Err(Error::Model(format!(
            "transposed convolution weights of {} values do not fit {cin}x{cout}x3x3x3",
            w.len()
        )));
    }
    (0..8)
        .map(|cls| {
            let (td, th, tw) = (TAPS[cls >> 2], TAPS[(cls >> 1) & 1], TAPS[cls & 1]);
            let mut wt = Vec::with_capacity(cout * cin * td.len() * th.len() * tw.len());
            for (co, s) in scale.iter().enumerate() {
                for &(_, kd) in td {
                    for ci in 0..cin {
                        for &(_, kh) in th {
                            for &(_, kw) in tw {
                                wt.push(s * w[(ci * cout + co) * 27 + (kd * 3 + kh) * 3 + kw]);
                            }
                        }
                    }
                }
            }
            Ok(ConvWeights::rect(&wt, cout, cin * td.len(), (th.len(), tw.len()), Some(shift))?.with_relu())
        })
        .collect()
}

/// Output slices whose transposed convolution is computed at once (parity planes held).
const BATCH: usize = 4;

/// The logits `[D, H, W]` from `skip` `[8, D, H, W]` and `coarse` `[16, D/2, H/2, W/2]`,
/// `chunk` hypotheses at a time, with the kernels of `isa`; buffers come from (and go back to)
/// `pool`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn logits(
    isa: Isa,
    skip: &[f32],
    coarse: &[f32],
    d: usize,
    h: usize,
    w: usize,
    wt: &HeadWeights,
    chunk: usize,
    pool: &Pool,
) -> Result<Vec<f32>> {
    if !d.is_multiple_of(2)
        || !h.is_multiple_of(2)
        || !w.is_multiple_of(2)
        || skip.len() != 8 * d * h * w
        || coarse.len() != 2 * d * h * w
    {
        return Err(Error::Shape(format!(
            "cost head: skip holds {} and coarse {} values for D={d}, H={h}, W={w} (even sides needed)",
            skip.len(),
            coarse.len()
        )));
    }
    match isa.level() {
        Level::Avx512 | Level::Avx2 => planar(skip, coarse, (d, h, w), wt, chunk, isa, pool, true),
        Level::Portable => Ok(portable::logits(skip, coarse, d, h, w, &wt.portable, chunk, isa)),
    }
}

/// [`logits`] over planes (see the module notes).
#[allow(clippy::too_many_arguments)]
fn planar(
    skip: &[f32],
    coarse: &[f32],
    (d, h, w): (usize, usize, usize),
    wt: &HeadWeights,
    chunk: usize,
    isa: Isa,
    pool: &Pool,
    fast_prob: bool,
) -> Result<Vec<f32>> {
    // `prob` several slices at a time with vector code, else as a convolution per slice.
    let fast_prob = fast_prob && cfg!(target_arch = "x86_64") && isa.is_vector();
    let (d2, h2, w2) = (d / 2, h / 2, w / 2);
    // Coarse planes `(slice, channel)` with a zero slice past the end; the taps at offset 1
    // read the zero far border.
    let mut z = Padded::bordered_in(pool, 16 * (d2 + 1), h2, w2, 1);
    let cplane = d2 * h2 * w2;
    z.rows_mut().for_each(|(p, y, row)| {
        let (s, ci) = (p / 16, p % 16);
        if s < d2 {
            row.copy_from_slice(&coarse[ci * cplane + (s * h2 + y) * w2..][..w2]);
        } else {
            row.fill(0.0);
        }
    });
    let chunk = chunk.clamp(1, d);
    // `y` planes `(j, channel)`: slice j of a chunk starting at d0 is output hypothesis
    // d0 + j - 1 (zero outside the volume), for `prob`'s depth taps.
    let mut y = Padded::bordered_in(pool, (chunk + 2) * 8, h, w, 1);
    let class_len = 8 * h2 * w2;
    let mut par = pool.dirty(BATCH.min(chunk + 2) * 4 * class_len);
    let mut logits = pool.dirty(d * h * w);
    let slice_len = 8 * y.plane_len();
    let result = (|| {
        for (k, lg) in logits.chunks_mut(chunk * h * w).enumerate() {
            let d0 = k * chunk;
            let nd = lg.len() / (h * w);
            // The previous chunk's last two slices are this one's first two.
            let j0 = if k == 0 {
                0
            } else {
                y.data.copy_within(chunk * slice_len..(chunk + 2) * slice_len, 0);
                2
            };
            for jb in (j0..nd + 2).step_by(BATCH) {
                let n = BATCH.min(nd + 2 - jb);
                let first = d0 + jb;
                deconv(&z, &wt.classes, 0, (d, h2, w2), first, &mut par[..n * 4 * class_len], isa)?;
                add_skip(&mut y, &par, skip, (d, h, w), first, jb..jb + n);
            }
            #[cfg(target_arch = "x86_64")]
            if fast_prob {
                // SAFETY: `isa` has vector code (checked above); `y` holds nd + 2 slices.
                unsafe { prob::prob(isa, &y, &wt.prob_flat, lg) };
                continue;
            }
            lg.par_chunks_mut(h * w).enumerate().try_for_each(|(i, out)| {
                let planes =
                    (0..8).flat_map(|c| (0..3).map(move |kd| (i + kd) * 8 + c)).map(|p| y.plane_offset(p));
                let input = ConvInput::new(&y.data, planes.collect(), (y.rows, y.stride, y.stride), 1, -1)?;
                conv::conv(isa, &input, &wt.prob, h, w, ConvOutput { data: out, planes: vec![0], stride: w })
            })?;
        }
        Ok(())
    })();
    z.recycle(pool);
    y.recycle(pool);
    pool.put(par);
    match result {
        Ok(()) => Ok(logits),
        Err(e) => {
            pool.put(logits);
            Err(e)
        }
    }
}

/// `ReLU(BN(deconv))` (weights from [`transposed_classes`]) of the output slices from
/// `first - 1` on as parity planes `par[slice][class ph * 2 + pw][channel][h2][w2]`; slices
/// outside the volume (`d` slices) are skipped. The input slice `s` is `z`'s planes
/// `(s0 + s) * cin..` with a zero slice after the last.
pub(crate) fn deconv(
    z: &Padded,
    classes: &[ConvWeights],
    s0: usize,
    (d, h2, w2): (usize, usize, usize),
    first: usize,
    par: &mut [f32],
    isa: Isa,
) -> Result<()> {
    let (cin, cout) = (classes[0].cin, classes[0].cout);
    par.par_chunks_mut(cout * h2 * w2).enumerate().try_for_each(|(job, out)| {
        let (dd, c4) = ((first + job / 4).wrapping_sub(1), job % 4);
        if dd >= d {
            return Ok(());
        }
        let taps = TAPS[dd & 1];
        let planes = taps.iter().flat_map(|&(jd, _)| (0..cin).map(move |ci| (s0 + dd / 2 + jd) * cin + ci));
        let input = ConvInput::new(
            &z.data,
            planes.map(|p| z.plane_offset(p)).collect(),
            (z.rows, z.stride, z.stride),
            1,
            0,
        )?;
        let planes = (0..cout).map(|co| co * h2 * w2).collect();
        conv::conv(
            isa,
            &input,
            &classes[(dd & 1) * 4 + c4],
            h2,
            w2,
            ConvOutput { data: out, planes, stride: w2 },
        )
    })
}

/// `y = skip + par` interleaved from the parity planes, for the chunk slices `js` (the first
/// of them output slice `first - 1`); slices outside the volume are zero.
fn add_skip(
    y: &mut Padded,
    par: &[f32],
    skip: &[f32],
    (d, h, w): (usize, usize, usize),
    first: usize,
    js: std::ops::Range<usize>,
) {
    let (h2, w2) = (h / 2, w / 2);
    let (rows, plane) = (y.rows, y.plane_len());
    let slices = &mut y.data[js.start * 8 * plane..js.end * 8 * plane];
    slices.par_chunks_mut(y.stride).enumerate().for_each(|(r, line)| {
        let (p, yp) = (r / rows, r % rows);
        if yp == 0 || yp > h {
            return;
        }
        let (j, c, oh) = (p / 8, p % 8, yp - 1);
        let row = &mut line[1..=w];
        let dd = (first + j).wrapping_sub(1);
        if dd >= d {
            row.fill(0.0);
            return;
        }
        let at = |pw: usize| &par[(((j * 4 + (oh & 1) * 2 + pw) * 8 + c) * h2 + oh / 2) * w2..][..w2];
        let sk = &skip[((c * d + dd) * h + oh) * w..][..w];
        for (((o, s), a), b) in row.chunks_exact_mut(2).zip(sk.chunks_exact(2)).zip(at(0)).zip(at(1)) {
            o[0] = a + s[0];
            o[1] = b + s[1];
        }
    });
}
#[cfg(test)]
mod tests {
    use super::*;

    /// The head written out as the definitions (transposed convolution by scattering).
    fn naive(skip: &[f32], coarse: &[f32], d: usize, h: usize, w: usize, flat: &[f32]) -> Vec<f32> {
        let (d2, h2, w2) = (d / 2, h / 2, w / 2);
        let n1 = 16 * 8 * 27;
        let mut t = vec![0f64; 8 * d * h * w];
        for ci in 0..16 {
            for id in 0..d2 {
                for ih in 0..h2 {
                    for iw in 0..w2 {
                        let x = f64::from(coarse[((ci * d2 + id) * h2 + ih) * w2 + iw]);
                        for co in 0..8 {
                            for kd in 0..3 {
                                for kh in 0..3 {
                                    for kw in 0..3 {
                                        let (od, oh, ow) = (2 * id + kd, 2 * ih + kh, 2 * iw + kw);
                                        if od == 0 || oh == 0 || ow == 0 || od > d || oh > h || ow > w {
                                            continue;
                                        }
                                        let wv = flat[(((ci * 8 + co) * 3 + kd) * 3 + kh) * 3 + kw];
                                        t[((co * d + od - 1) * h + oh - 1) * w + ow - 1] += x * f64::from(wv);
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        let plane = d * h * w;
        let y: Vec<f64> = (0..8 * plane)
            .map(|i| {
                let c = i / plane;
                (t[i] * f64::from(flat[n1 + c]) + f64::from(flat[n1 + 8 + c])).max(0.0) + f64::from(skip[i])
            })
            .collect();
        let mut out = vec![0f32; plane];
        for od in 0..d {
            for oh in 0..h {
                for ow in 0..w {
                    let mut acc = 0f64;
                    for c in 0..8 {
                        for kd in 0..3 {
                            for kh in 0..3 {
                                for kw in 0..3 {
                                    let (a, b, e) = (od + kd, oh + kh, ow + kw);
                                    if a == 0 || b == 0 || e == 0 || a > d || b > h || e > w {
                                        continue;
                                    }
                                    let p = f64::from(flat[n1 + 16 + ((c * 3 + kd) * 3 + kh) * 3 + kw]);
                                    acc += p * y[((c * d + a - 1) * h + b - 1) * w + e - 1];
                                }
                            }
                        }
                    }
                    out[(od * h + oh) * w + ow] = acc as f32;
                }
            }
        }
        out
    }

    pub(crate) fn random(n: usize, state: &mut u32) -> Vec<f32> {
        (0..n)
            .map(|_| {
                *state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (*state >> 8) as f32 / (1u32 << 24) as f32 - 0.5
            })
            .collect()
    }

    #[test]
    fn head_matches_the_definition() {
        // Odd numbers of 16-pixel vectors and tails in the parity planes (w/2 = 5, 17, 21) and in
        // `prob`'s rows (w = 10, 34, 42), heights that leave partial row tiles.
        let mut state = 12345u32;
        let pool = Pool::default();
        for (d, h, w) in [(4, 6, 10), (6, 10, 34), (8, 14, 42)] {
            let flat = random(HEAD_LEN, &mut state);
            let skip = random(8 * d * h * w, &mut state);
            let coarse = random(2 * d * h * w, &mut state);
            let wt = HeadWeights::from_flat(&flat).unwrap();
            let want = naive(&skip, &coarse, d, h, w, &flat);
            for (isa, chunk) in Isa::here().into_iter().flat_map(|isa| [1, 3, d, d + 5].map(|c| (isa, c))) {
                let fast = planar(&skip, &coarse, (d, h, w), &wt, chunk, isa, &pool, true).unwrap();
                let planar = planar(&skip, &coarse, (d, h, w), &wt, chunk, isa, &pool, false).unwrap();
                let portable = portable::logits(&skip, &coarse, d, h, w, &wt.portable, chunk, isa);
                let chosen = logits(isa, &skip, &coarse, d, h, w, &wt, chunk, &pool).unwrap();
                for (name, got) in
                    [("planar", planar), ("fast", fast), ("portable", portable), ("chosen", chosen)]
                {
                    for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                        assert!(
                            (a - b).abs() < 1e-4,
                            "{isa} {d}x{h}x{w} {name} chunk {chunk} {i}: {a} vs {b}"
                        );
                    }
                }
            }
            assert!(logits(Isa::best(), &skip, &coarse[1..], d, h, w, &wt, 4, &pool).is_err());
        }
    }
}

#[cfg(test)]
mod speed {
    use super::*;

    /// The head at the three stages of a 640x512 input (`d, h, w, chunk`).
    #[test]
    #[ignore]
    fn head_speed() {
        let pool = Pool::default();
        for (d, h, w, chunk) in [(48, 64, 80, 48), (32, 128, 160, 32), (8, 256, 320, 8)] {
            let mut state = 7u32;
            let mut rnd = |n| tests::random(n, &mut state);
            let wt = HeadWeights::from_flat(&rnd(HEAD_LEN)).unwrap();
            let (skip, coarse) = (rnd(8 * d * h * w), rnd(2 * d * h * w));
            let flop = 1296.0 * (d * h * w) as f64;
            let time = |f: &dyn Fn() -> Vec<f32>| {
                drop(f());
                let t = std::time::Instant::now();
                for _ in 0..5 {
                    pool.put(f());
                }
                t.elapsed().as_secs_f64() / 5.0
            };
            for isa in Isa::here() {
                let a = time(&|| planar(&skip, &coarse, (d, h, w), &wt, chunk, isa, &pool, true).unwrap());
                let b = time(&|| portable::logits(&skip, &coarse, d, h, w, &wt.portable, chunk, isa));
                eprintln!(
                    "{isa} {d}x{h}x{w} chunk {chunk}: planar {:.2} ms ({:.0} GFLOP/s), portable {:.2} ms ({:.0} GFLOP/s)",
                    a * 1e3,
                    flop / a / 1e9,
                    b * 1e3,
                    flop / b / 1e9
                );
            }
        }
    }
}
