//! The banded dynamic convolution: branches convolved and combined one L2-sized band of rows at
//! a time, with the instance-norm moments gathered on the way, and the normalisation passes.

use rayon::prelude::*;

use super::DynLayer;
use crate::engine::buffers::Pool;
use crate::error::Result;
use crate::native::conv::{conv_serial, ConvOutput, Padded};
use crate::native::simd::exp;
use crate::native::Isa;

/// Bytes of branch outputs one band of rows may hold (about half of a core's L2 cache).
pub(super) const BAND_BYTES: usize = 512 << 10;

/// Where a dynamic layer's branch outputs come from.
pub(super) enum Branches<'a> {
    /// Convolve this input, band by band.
    Of(&'a Padded),
    /// Computed beforehand over the whole image (the stem's, shared by a view's pairs).
    Whole(&'a [Vec<f32>]),
}

/// Count, mean and sum of squared deviations of a run of values (merged in a fixed order, so
/// the statistics do not depend on the schedule).
#[derive(Clone, Copy, Default)]
pub(super) struct Moments {
    n: f64,
    mean: f64,
    m2: f64,
}

impl Moments {
    #[inline(always)]
    fn of(r: &[f32]) -> Self {
        let n = r.len() as f64;
        if r.is_empty() {
            return Self::default();
        }
        let mean = lane_sum(r, |v| v) / n;
        let m = mean as f32;
        // Deviations from the rounded mean, corrected to the exact one.
        let d = f64::from(m) - mean;
        let m2 = (lane_sum(r, |v| (v - m) * (v - m)) - n * d * d).max(0.0);
        Self { n, mean, m2 }
    }

    fn merge(self, o: Self) -> Self {
        let n = self.n + o.n;
        if n == 0.0 {
            return self;
        }
        let delta = o.mean - self.mean;
        Self { n, mean: self.mean + delta * o.n / n, m2: self.m2 + o.m2 + delta * delta * self.n * o.n / n }
    }

    /// `(mean, 1 / sqrt(var + 1e-5))` of instance norm.
    fn norm(self) -> (f32, f32) {
        let var = if self.n > 0.0 { self.m2 / self.n } else { 0.0 };
        (self.mean as f32, (1.0 / (var + 1e-5).sqrt()) as f32)
    }
}

/// What [`dyn_rows`] returns: rows, NC and instance-norm statistics.
pub(super) type DynRows = (Vec<f32>, Vec<f32>, Vec<(f32, f32)>);

/// A dynamic convolution (spec section 3) before its instance norm: per pixel the curvatures
/// from the direction field, the attention weights (softmax at the folded temperature), then
/// `sum_k w_k * conv_k` as `[h][cout][w]`, `NC = sum_k w_k * curv_k` as `[h][w]` (unspecified
/// unless `want_nc`) and per channel the instance norm's `(mean, 1 / sqrt(var + eps))`.
/// Branches of an input are convolved and combined one band of rows at a time, sized to stay
/// in L2, so they never exist as whole maps (three of them were most of the memory traffic).
#[allow(clippy::too_many_arguments)]
pub(super) fn dyn_rows(
    layer: &DynLayer,
    src: Branches<'_>,
    h: usize,
    w: usize,
    epi: [f32; 3],
    level: u32,
    want_nc: bool,
    isa: Isa,
    pool: &Pool,
) -> Result<DynRows> {
    let cout = layer.cout;
    let k = layer.merged.len();
    let tr = layer.merged[0].tile_rows().max(1);
    let per_row = (k * (cout + 3) * w * 4).max(1);
    // At least 8 bands, for the two cores' balance.
    let band = (BAND_BYTES / per_row / tr * tr).clamp(tr, h.div_ceil(8).next_multiple_of(tr));
    let mut out = pool.dirty(h * cout * w);
    let mut nc = pool.dirty(h * w);
    let bands: Vec<Result<Vec<Moments>>> = out
        .par_chunks_mut(band * cout * w)
        .zip(nc.par_chunks_mut(band * w))
        .enumerate()
        .map(|(b, (ob, nb))| {
            let (y0, bh) = (b * band, ob.len() / (cout * w).max(1));
            let mut bufs = Vec::new();
            let (slices, plane, first_row): (Vec<&[f32]>, usize, usize) = match &src {
                Branches::Of(x) => {
                    for m in &layer.merged {
                        let first = -((m.kh as isize - 1) / 2);
                        let mut buf = pool.dirty(m.cout * bh * w);
                        let planes = (0..m.cout).map(|o| o * bh * w).collect();
                        let o = ConvOutput { data: &mut buf, planes, stride: w };
                        conv_serial(isa, &x.input_from(y0, first)?, m, bh, w, o)?;
                        bufs.push(buf);
                    }
                    (bufs.iter().map(|v| &v[..]).collect(), bh * w, y0)
                }
                Branches::Whole(all) => (all.iter().map(|v| &v[..]).collect(), h * w, 0),
            };
            let job = CombineJob { layer, branches: &slices, plane, first_row, w, epi, level };
            let mut moments = vec![Moments::default(); cout];
            // One scratch row for the band's rows.
            let mut scratch = vec![0f32; (2 * k + 3) * w];
            for (r, (row, ncr)) in ob.chunks_exact_mut(cout * w).zip(nb.chunks_exact_mut(w)).enumerate() {
                let ncr = want_nc.then_some(ncr);
                if k == 2 {
                    with_simd!(isa, job.row::<2>(y0 + r, row, ncr, &mut scratch))
                } else {
                    with_simd!(isa, job.row::<3>(y0 + r, row, ncr, &mut scratch))
                }
                for (m, r) in moments.iter_mut().zip(row.chunks_exact(w)) {
                    *m = m.merge(with_simd!(isa, Moments::of(r)));
                }
            }
            drop(slices);
            bufs.into_iter().for_each(|b| pool.put(b));
            Ok(moments)
        })
        .collect();
    let mut total = vec![Moments::default(); cout];
    for band in bands {
        for (t, m) in total.iter_mut().zip(band?) {
            *t = t.merge(m);
        }
    }
    Ok((out, nc, total.into_iter().map(Moments::norm).collect()))
}

pub(super) struct CombineJob<'a> {
    layer: &'a DynLayer,
    /// Per kernel its `3 + cout` output planes of `plane` values, holding rows from `first_row`.
    branches: &'a [&'a [f32]],
    plane: usize,
    first_row: usize,
    w: usize,
    epi: [f32; 3],
    level: u32,
}

impl CombineJob<'_> {
    #[inline(always)]
    /// Output row `y`; `scratch` holds at least `(2 * K + 3) * w` values (all written before
    /// they are read).
    fn row<const K: usize>(&self, y: usize, row: &mut [f32], nc: Option<&mut [f32]>, scratch: &mut [f32]) {
        let w = self.w;
        let (hw, at) = (self.plane, (y - self.first_row) * w);
        let scale = (1u32 << self.level) as f32;
        let (ex, ey, ew) = (self.epi[0] / scale, self.epi[1] / scale, self.epi[2]);
        let yf = y as f32 * ew - ey;
        // Scratch: curvatures and weights per kernel, and the direction field's products
        // (u^2, 2uv, v^2), shared by the K kernels.
        let (curv, rest) = scratch.split_at_mut(K * w);
        let (wts, rest) = rest.split_at_mut(K * w);
        let (duu, rest) = rest.split_at_mut(w);
        let (duv, dvv) = rest.split_at_mut(w);
        for x in 0..w {
            let u = x as f32 * ew - ex;
            let n = (u * u + yf * yf).sqrt() + 1e-6;
            let (u, v) = (u / n, yf / n);
            duu[x] = u * u;
            duv[x] = 2.0 * u * v;
            dvv[x] = v * v;
        }
        for (kk, c) in curv.chunks_exact_mut(w).enumerate() {
            let b = &self.branches[kk];
            let a = |j: usize| &b[j * hw + at..j * hw + at + w];
            let (a0, a1, a2) = (a(0), a(1), a(2));
            for x in 0..w {
                c[x] = a0[x] * duu[x] + a1[x] * duv[x] + a2[x] * dvv[x];
            }
        }
        let l = self.layer;
        // Attention logits per kernel into `wts`, then the softmax over them: loops over slices
        // of the row, which vectorise (a per-pixel loop over small arrays did not).
        for j in 0..4 {
            let hid = &mut wts[..w];
            hid.fill(l.hidden_b[j]);
            for kk in 0..K {
                let (hw, c) = (l.hidden_w[j * K + kk], &curv[kk * w..(kk + 1) * w]);
                for x in 0..w {
                    hid[x] += hw * c[x];
                }
            }
            for v in hid.iter_mut() {
                *v = v.max(0.0);
            }
            // Hidden unit j's share of each logit, into the scratch beside the weights.
            let k_out = if K == 2 { 1 } else { K };
            for kk in (0..k_out).rev() {
                let lw = l.logits[kk * 4 + j];
                let (hid, rest) = wts.split_at_mut(w);
                let z = if kk == 0 { &mut duu[..] } else { &mut rest[(kk - 1) * w..kk * w] };
                let z = &mut z[..w];
                if j == 0 {
                    for x in 0..w {
                        z[x] = lw * hid[x];
                    }
                } else {
                    for x in 0..w {
                        z[x] += lw * hid[x];
                    }
                }
            }
        }
        if K == 2 {
            // Sigmoid of l0 - l1 (held in `duu`).
            let (w0, w1) = wts.split_at_mut(w);
            for x in 0..w {
                w0[x] = 1.0 / (1.0 + exp(-duu[x]));
                w1[x] = 1.0 / (1.0 + exp(duu[x]));
            }
        } else {
            // Logit 0 in `duu`, logits 1.. in `wts[w..]`.
            let (w0, rest) = wts.split_at_mut(w);
            let (w1, w2) = rest.split_at_mut(w);
            let w2 = &mut w2[..w];
            for x in 0..w {
                let (z0, z1, z2) = (duu[x], w1[x], w2[x]);
                let m = z0.max(z1).max(z2);
                let (e0, e1, e2) = (exp(z0 - m), exp(z1 - m), exp(z2 - m));
                let sum = e0 + e1 + e2;
                w0[x] = e0 / sum;
                w1[x] = e1 / sum;
                w2[x] = e2 / sum;
            }
        }
        for (o, r) in row.chunks_exact_mut(w).enumerate() {
            let src = |kk: usize| &self.branches[kk][(3 + o) * hw + at..(3 + o) * hw + at + w];
            let (b0, w0) = (src(0), &wts[..w]);
            for x in 0..w {
                r[x] = w0[x] * b0[x];
            }
            for kk in 1..K {
                let (bk, wk) = (src(kk), &wts[kk * w..(kk + 1) * w]);
                for x in 0..w {
                    r[x] += wk[x] * bk[x];
                }
            }
        }
        if let Some(ncr) = nc {
            for x in 0..w {
                let mut s = wts[x] * curv[x];
                for kk in 1..K {
                    s += wts[kk * w + x] * curv[kk * w + x];
                }
                ncr[x] = s;
            }
        }
    }
}

#[derive(Clone, Copy)]
pub(super) enum Act {
    Leaky,
    Tanh,
}

/// Instance norm (no affine, eps 1e-5) and the activation, of `[h][c][w]` rows into `dst`'s
/// interior.
pub(super) fn block(src: &[f32], c: usize, h: usize, w: usize, act: Act, dst: &mut Padded, isa: Isa) {
    let stats = stats_by(isa, c, h, |y, o| &src[(y * c + o) * w..(y * c + o + 1) * w]);
    dst.rows_mut().for_each(|(o, y, row)| {
        with_simd!(isa, apply(&src[(y * c + o) * w..(y * c + o + 1) * w], stats[o], act, row))
    });
}

/// Instance norm with the statistics given and the activation, of `[h][c][w]` rows into
/// `dst`'s interior.
pub(super) fn normalise(
    src: &[f32],
    stats: &[(f32, f32)],
    h: usize,
    w: usize,
    act: Act,
    dst: &mut Padded,
    isa: Isa,
) {
    let c = stats.len();
    debug_assert_eq!(src.len(), h * c * w);
    dst.rows_mut().for_each(|(o, y, row)| {
        with_simd!(isa, apply(&src[(y * c + o) * w..(y * c + o + 1) * w], stats[o], act, row))
    });
}

/// [`block`] (LeakyReLU) of planes `[c][h][w]`.
pub(super) fn block_planes(src: &[f32], h: usize, w: usize, dst: &mut Padded, isa: Isa) {
    let c = dst.c;
    let stats = stats_by(isa, c, h, |y, o| &src[(o * h + y) * w..(o * h + y + 1) * w]);
    dst.rows_mut().for_each(|(o, y, row)| {
        with_simd!(isa, apply(&src[(o * h + y) * w..(o * h + y + 1) * w], stats[o], Act::Leaky, row))
    });
}

/// Sum of a row in 16 float32 lanes (rows are short; the rows' sums are then added in f64, so
/// the statistics stay at least as accurate as torch's).
#[inline(always)]
pub(super) fn lane_sum(r: &[f32], f: impl Fn(f32) -> f32) -> f64 {
    let mut acc = [0f32; 16];
    let mut chunks = r.chunks_exact(16);
    for ch in &mut chunks {
        for l in 0..16 {
            acc[l] += f(ch[l]);
        }
    }
    let tail: f32 = chunks.remainder().iter().map(|&v| f(v)).sum();
    acc.iter().map(|&v| v as f64).sum::<f64>() + tail as f64
}

/// Per channel `(mean, 1 / sqrt(var + 1e-5))` over rows `row(y, channel)`: each row's
/// [`Moments`] merged in row order, channels in parallel (so the result does not depend on the
/// schedule).
pub(super) fn stats_by<'a>(
    isa: Isa,
    c: usize,
    h: usize,
    row: impl Fn(usize, usize) -> &'a [f32] + Sync,
) -> Vec<(f32, f32)> {
    (0..c)
        .into_par_iter()
        .map(|o| {
            (0..h).fold(Moments::default(), |m, y| m.merge(with_simd!(isa, Moments::of(row(y, o))))).norm()
        })
        .collect()
}

#[inline(always)]
pub(super) fn apply(src: &[f32], (mean, inv): (f32, f32), act: Act, dst: &mut [f32]) {
    match act {
        Act::Leaky => {
            for (d, &s) in dst.iter_mut().zip(src) {
                let v = (s - mean) * inv;
                *d = if v > 0.0 { v } else { 0.1 * v };
            }
        }
        Act::Tanh => {
            // Indexed over equal lengths so that the loop vectorises.
            let n = dst.len().min(src.len());
            let (dst, src) = (&mut dst[..n], &src[..n]);
            for i in 0..n {
                let v = (src[i] - mean) * inv;
                dst[i] = 1.0 - 2.0 / (exp(2.0 * v) + 1.0);
            }
        }
    }
}
