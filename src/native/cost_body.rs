//! The body of each stage's 3D U-Net after `conv0` (the `stageN_cost_rest` graph, spec section
//! 4) with [`conv::conv`]: from `skip = conv0(cost)` `[8][D][H][W]` to the input of `conv11`,
//! `coarse = c2 + conv9(c4 + conv7(conv6(conv5(c4))))` with `c2 = conv2(conv1(skip))` and
//! `c4 = conv4(conv3(c2))`, each layer a convolution with its batch norm folded and a ReLU.
//!
//! Volumes between layers are [`Vol`]s: padded planes `(slice + 1, channel)` with a zero slice
//! before the first and after the last, so a 3x3x3 convolution of output slice `od` reads the
//! planes `(od + kd, ci)` as `3 * cin` input planes of a 2D convolution. The stride-2
//! convolutions read the four polyphase planes of each input slice (2x2 taps, as
//! `feature_net::Downsample`), built a few slices at a time; the transposed ones run as the
//! head's parity classes ([`head::deconv`]).

use rayon::prelude::*;

use super::head::{self, HeadWeights};
use crate::engine::buffers::Pool;
use crate::error::{Error, Result};
use crate::native::conv::{self, ConvInput, ConvOutput, ConvWeights, Padded};
use crate::native::feature_net::polyphase_weights;
use crate::native::weights::{tensor, TensorMap};
use crate::native::winograd3d::{self, Sink, Source};
use crate::native::{Bf16, Isa};

/// Bytes of polyphase planes the stride-2 convolutions hold at once (at least three slices).
const PHASE_BYTES: usize = 32 << 20;
/// Output slices of a transposed convolution computed at once.
const UP_BATCH: usize = 4;

/// One stage's body weights and the head's, from `kernel_weights`.
pub(crate) struct Body {
    /// conv1, conv3, conv5 over planes `(ci, kd, phase)` with 2x2 taps.
    down: [ConvWeights; 3],
    /// conv2, conv4, conv6 over planes `(ci, kd)`.
    same: [ConvWeights; 3],
    /// conv7, conv9 as parity classes.
    up: [Vec<ConvWeights>; 2],
    pub(crate) head: HeadWeights,
}

impl Body {
    /// `stage{stage}.conv{1..7,9}` and `stage{stage}.head` from `map`.
    pub(crate) fn load(map: &TensorMap, stage: usize) -> Result<Self> {
        let get = |k: usize| -> Result<(&[usize], &[f32], &[f32])> {
            let (shape, w) = tensor(map, &format!("stage{stage}.conv{k}.weight"))?;
            let (_, b) = tensor(map, &format!("stage{stage}.conv{k}.bias"))?;
            if shape.len() != 5 || shape[2..] != [3, 3, 3] {
                return Err(Error::Model(format!(
                    "kernel_weights stage{stage}.conv{k}.weight: shape {shape:?}"
                )));
            }
            Ok((shape, w, b))
        };
        // Channels along the body: 8 -> 16 -> 16 -> 32 -> 32 -> 64 -> 64 -> 32 -> 16.
        let chain = [(1, 8, 16), (2, 16, 16), (3, 16, 32), (4, 32, 32), (5, 32, 64), (6, 64, 64)];
        let mut down = Vec::new();
        let mut same = Vec::new();
        for (k, cin, cout) in chain {
            let (shape, w, b) = get(k)?;
            if shape[..2] != [cout, cin] {
                return Err(Error::Model(format!(
                    "kernel_weights stage{stage}.conv{k}.weight: shape {shape:?}"
                )));
            }
            if k % 2 == 1 {
                down.push(
                    ConvWeights::rect(&polyphase(w, cout, cin), cout, cin * 12, (2, 2), Some(b))?.with_relu(),
                );
            } else {
                same.push(ConvWeights::new(w, cout, cin * 3, 3, Some(b))?.with_relu());
            }
        }
        let mut up = Vec::new();
        for (k, cin, cout) in [(7, 64, 32), (9, 32, 16)] {
            let (shape, w, b) = get(k)?;
            if shape[..2] != [cin, cout] {
                return Err(Error::Model(format!(
                    "kernel_weights stage{stage}.conv{k}.weight: shape {shape:?}"
                )));
            }
            up.push(head::transposed_classes(w, &vec![1.0; cout], b, cin)?);
        }
        let head = HeadWeights::from_flat(&tensor(map, &format!("stage{stage}.head"))?.1)?;
        let [d1, d3, d5]: [ConvWeights; 3] = down.try_into().map_err(|_| Error::Model("body".into()))?;
        let [s2, s4, s6]: [ConvWeights; 3] = same.try_into().map_err(|_| Error::Model("body".into()))?;
        let [u7, u9]: [Vec<ConvWeights>; 2] = up.try_into().map_err(|_| Error::Model("body".into()))?;
        Ok(Self { down: [d1, d3, d5], same: [s2, s4, s6], up: [u7, u9], head })
    }

    /// Runs the layers `conv1` .. `conv9` and the head's `conv11` numbered in `layers` in bf16
    /// (see [`ConvWeights::use_bf16`]); `prob` (the logits of the softmax) stays fp32.
    pub(crate) fn use_bf16(&mut self, cpu: Bf16, layers: &[usize]) {
        let on = |k: usize| layers.contains(&k);
        let plain = [1, 3, 5].into_iter().zip(self.down.iter_mut());
        for (k, w) in plain.chain([2, 4, 6].into_iter().zip(self.same.iter_mut())) {
            if on(k) {
                w.use_bf16(cpu, 0);
            }
        }
        for (k, classes) in [7, 9].into_iter().zip(self.up.iter_mut()) {
            if on(k) {
                classes.iter_mut().for_each(|w| w.use_bf16(cpu, 0));
            }
        }
        if on(11) {
            self.head.use_bf16(cpu);
        }
    }

    /// Runs the stride-1 layers `conv2`, `conv4`, `conv6` listed in `layers` as `(k, m)`
    /// through Winograd F(m, 3) down their rows (see [`ConvWeights::use_fast`]).
    pub(crate) fn use_fast(&mut self, layers: &[(usize, usize)]) -> Result<()> {
        for &(k, m) in layers {
            match k {
                2 | 4 | 6 => self.same[k / 2 - 1].use_fast(m)?,
                _ => {
                    return Err(Error::Model(format!(
                        "fast convolution: U-Net layer conv{k} has no fast form"
                    )))
                }
            }
        }
        Ok(())
    }

    /// Runs the stride-1 layers `conv2`, `conv4`, `conv6` listed in `layers` as Winograd
    /// F(2x2x2, 3x3x3) (see [`ConvWeights::use_winograd3d`]; before any 1D fast form).
    pub(crate) fn use_winograd3d(&mut self, layers: &[usize]) -> Result<()> {
        for &k in layers {
            match k {
                2 | 4 | 6 => self.same[k / 2 - 1].use_winograd3d(true)?,
                _ => {
                    return Err(Error::Model(format!(
                        "3D Winograd: U-Net layer conv{k} is not a stride-1 3x3x3"
                    )))
                }
            }
        }
        Ok(())
    }

    /// `coarse` `[16][D/2][H/2][W/2]` from `skip` `[8][D][H][W]` (sides multiples of 8).
    pub(crate) fn coarse(
        &self,
        skip: &[f32],
        (d, h, w): (usize, usize, usize),
        isa: Isa,
        pool: &Pool,
    ) -> Result<Vec<f32>> {
        if !(d.is_multiple_of(8) && h.is_multiple_of(8) && w.is_multiple_of(8)) || skip.len() != 8 * d * h * w
        {
            return Err(Error::Shape(format!(
                "cost body: skip holds {} values for D={d}, H={h}, W={w} (multiples of 8 needed)",
                skip.len()
            )));
        }
        let dense = |c: usize, s: usize, y: usize| &skip[((c * d + s) * h + y) * w..][..w];
        let c1 = down(dense, (d, h, w), &self.down[0], isa, pool)?;
        let c2 = same(&c1, &self.same[0], isa, pool)?;
        c1.recycle(pool);
        let c3 = down(|c, s, y| c2.row(c, s, y), c2.dims(), &self.down[1], isa, pool)?;
        let c4 = same(&c3, &self.same[1], isa, pool)?;
        c3.recycle(pool);
        let c5 = down(|c, s, y| c4.row(c, s, y), c4.dims(), &self.down[2], isa, pool)?;
        let c6 = same(&c5, &self.same[2], isa, pool)?;
        c5.recycle(pool);
        let x7 = up(&c6, &self.up[0], &c4, isa, pool)?;
        c6.recycle(pool);
        c4.recycle(pool);
        let x9 = up(&x7, &self.up[1], &c2, isa, pool)?;
        x7.recycle(pool);
        c2.recycle(pool);
        let coarse = x9.to_dense(pool);
        x9.recycle(pool);
        Ok(coarse)
    }
}

/// `[cout][cin][3][3][3]` as `[cout][(ci * 3 + kd) * 4 + phase][2][2]` (each depth tap a plane).
fn polyphase(w: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    polyphase_weights(w, cout, cin * 3)
}

/// `c` channels of `d` slices of `h x w`, as padded planes `(slice + 1, channel)` with zero
/// slices at both ends.
pub(crate) struct Vol {
    c: usize,
    d: usize,
    p: Padded,
}

impl Vol {
    /// A volume whose interior the caller writes in full (borders and end slices zero).
    fn new(pool: &Pool, c: usize, (d, h, w): (usize, usize, usize)) -> Self {
        let mut p = Padded::bordered_in(pool, c * (d + 2), h, w, 1);
        p.rows_mut().for_each(|(pl, _, row)| {
            if pl < c || pl >= c * (d + 1) {
                row.fill(0.0);
            }
        });
        Self { c, d, p }
    }

    fn dims(&self) -> (usize, usize, usize) {
        (self.d, self.p.h, self.p.w)
    }

    fn row(&self, c: usize, s: usize, y: usize) -> &[f32] {
        self.p.row((s + 1) * self.c + c, y)
    }

    fn slice_len(&self) -> usize {
        self.c * self.p.plane_len()
    }

    /// The interior slices' data, one slice per chunk of [`Vol::slice_len`].
    fn slices_mut(&mut self) -> &mut [f32] {
        let n = self.slice_len();
        &mut self.p.data[n..(self.d + 1) * n]
    }

    /// Where output channel `o` of a slice starts, relative to its slice.
    fn out_planes(&self) -> Vec<usize> {
        (0..self.c).map(|o| o * self.p.plane_len() + self.p.stride + 1).collect()
    }

    fn to_dense(&self, pool: &Pool) -> Vec<f32> {
        let (d, h, w) = self.dims();
        let mut out = pool.dirty(self.c * d * h * w);
        out.par_chunks_mut(w).enumerate().for_each(|(r, row)| {
            let (c, s, y) = (r / (d * h), (r / h) % d, r % h);
            row.copy_from_slice(self.row(c, s, y));
        });
        out
    }

    fn recycle(self, pool: &Pool) {
        self.p.recycle(pool);
    }
}

/// `ReLU(conv)` with 3x3x3 taps, stride 1, padding 1.
fn same(src: &Vol, wt: &ConvWeights, isa: Isa, pool: &Pool) -> Result<Vol> {
    let (d, h, w) = src.dims();
    let cin = src.c;
    let mut dst = Vol::new(pool, wt.cout, (d, h, w));
    if let Some(fast) = wt.winograd3d() {
        let sp = &src.p;
        let (c, rows, stride) = (dst.c, dst.p.rows, dst.p.stride);
        let src_at = |ci: usize, s: usize, y: usize| {
            (s < d + 2 && y < sp.rows).then(|| sp.plane_offset(s * cin + ci) + y * sp.stride)
        };
        let out_at =
            |co: usize, s: usize, y: usize| ((s + 1) * c + co) * rows * stride + (y + 1) * stride + 1;
        let source = Source { data: &sp.data, at: &src_at };
        let out_at: &(dyn Fn(usize, usize, usize) -> usize + Sync) = &out_at;
        winograd3d::conv3(isa, &source, fast, (d, h, w), Sink { data: &mut dst.p.data, at: out_at })?;
        return Ok(dst);
    }
    let (planes, stride, n) = (dst.out_planes(), dst.p.stride, dst.slice_len());
    dst.slices_mut().par_chunks_mut(n).enumerate().try_for_each(|(od, out)| {
        let inp = (0..cin).flat_map(|ci| (0..3).map(move |kd| src.p.plane_offset((od + kd) * cin + ci)));
        let input =
            ConvInput::new(&src.p.data, inp.collect(), (src.p.rows, src.p.stride, src.p.stride), 1, -1)?;
        conv::conv(isa, &input, wt, h, w, ConvOutput { data: out, planes: planes.clone(), stride })
    })?;
    Ok(dst)
}

/// `ReLU(conv)` with 3x3x3 taps, stride 2, padding 1, of the `(d, h, w)` volume whose rows
/// `row(channel, slice, y)` gives; the input slices' polyphase planes are built a few output
/// slices at a time.
fn down<'a>(
    row: impl Fn(usize, usize, usize) -> &'a [f32] + Sync,
    (d, h, w): (usize, usize, usize),
    wt: &ConvWeights,
    isa: Isa,
    pool: &Pool,
) -> Result<Vol> {
    let (cin, (d2, h2, w2)) = (wt.cin / 12, (d / 2, h / 2, w / 2));
    let mut dst = Vol::new(pool, wt.cout, (d2, h2, w2));
    let (planes, stride, n) = (dst.out_planes(), dst.p.stride, dst.slice_len());
    let slice_bytes = 4 * cin * 4 * (h2 + 5) * (w2 + 18);
    let per = ((PHASE_BYTES / slice_bytes).max(3) - 1) / 2;
    for (k, outs) in dst.slices_mut().chunks_mut(per * n).enumerate() {
        let od0 = k * per;
        let m = outs.len() / n;
        // Planes (j, ci, phase) of input slice 2 * od0 - 1 + j.
        let mut ph = Padded::bordered_in(pool, (2 * m + 1) * cin * 4, h2, w2, 1);
        ph.rows_mut().for_each(|(p, y, out)| {
            let (j, ci, phase) = (p / (4 * cin), (p / 4) % cin, p % 4);
            let s = (2 * od0 + j).wrapping_sub(1);
            if s >= d {
                out.fill(0.0);
                return;
            }
            let src = &row(ci, s, 2 * y + (phase >> 1))[phase & 1..];
            for (o, v) in out.iter_mut().zip(src.iter().step_by(2)) {
                *o = *v;
            }
        });
        let result = outs.par_chunks_mut(n).enumerate().try_for_each(|(jj, out)| {
            let inp = (0..cin).flat_map(|ci| {
                (0..3).flat_map(move |kd| (0..4).map(move |phase| ((2 * jj + kd) * cin + ci) * 4 + phase))
            });
            let inp = inp.map(|p| ph.plane_offset(p)).collect();
            let input = ConvInput::new(&ph.data, inp, (ph.rows, ph.stride, ph.stride), 1, -1)?;
            conv::conv(isa, &input, wt, h2, w2, ConvOutput { data: out, planes: planes.clone(), stride })
        });
        ph.recycle(pool);
        result?;
    }
    Ok(dst)
}

/// `skip + ReLU(deconv(src))`: the stride-2 transposed convolution of `classes` (see
/// [`head::transposed_classes`]) to twice `src`'s sides, plus `skip` of that size.
fn up(src: &Vol, classes: &[ConvWeights], skip: &Vol, isa: Isa, pool: &Pool) -> Result<Vol> {
    let (d, h, w) = skip.dims();
    let (h2, w2, c) = (h / 2, w / 2, skip.c);
    if src.dims() != (d / 2, h2, w2) || classes[0].cout != c {
        return Err(Error::Shape("cost body: transposed convolution sizes do not match".into()));
    }
    let mut dst = Vol::new(pool, c, (d, h, w));
    let class_len = c * h2 * w2;
    let mut par = pool.dirty(UP_BATCH.min(d) * 4 * class_len);
    let (rows, stride, n) = (dst.p.rows, dst.p.stride, dst.slice_len());
    let result = dst.slices_mut().chunks_mut(UP_BATCH * n).enumerate().try_for_each(|(k, outs)| {
        let od0 = k * UP_BATCH;
        let m = outs.len() / n;
        head::deconv(&src.p, classes, 1, (d, h2, w2), od0 + 1, &mut par[..m * 4 * class_len], isa)?;
        let par = &par;
        outs.par_chunks_mut(stride).enumerate().for_each(|(r, line)| {
            let (p, yp) = (r / rows, r % rows);
            if yp == 0 || yp > h {
                return;
            }
            let (j, ch, oh) = (p / c, p % c, yp - 1);
            let at = |pw: usize| &par[(((j * 4 + (oh & 1) * 2 + pw) * c + ch) * h2 + oh / 2) * w2..][..w2];
            let sk = skip.row(ch, od0 + j, oh);
            for (((o, s), a), b) in
                line[1..=w].chunks_exact_mut(2).zip(sk.chunks_exact(2)).zip(at(0)).zip(at(1))
            {
                o[0] = a + s[0];
                o[1] = b + s[1];
            }
        });
        Ok(())
    });
    pool.put(par);
    result.map(|()| dst)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random(n: usize, state: &mut u32) -> Vec<f32> {
        (0..n)
            .map(|_| {
                *state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (*state >> 8) as f32 / (1u32 << 24) as f32 - 0.5
            })
            .collect()
    }

    /// ReLU(conv3d) `[cout][cin][3][3][3]`, padding 1, of `x` `[cin][d][h][w]`, in f64.
    fn conv3d(
        x: &[f32],
        cin: usize,
        (d, h, w): (usize, usize, usize),
        wt: &[f32],
        b: &[f32],
        stride: usize,
    ) -> Vec<f64> {
        let cout = b.len();
        let (od, oh, ow) = (d / stride, h / stride, w / stride);
        let mut out = vec![0f64; cout * od * oh * ow];
        for o in 0..cout {
            for z in 0..od {
                for y in 0..oh {
                    for xx in 0..ow {
                        let mut acc = f64::from(b[o]);
                        for i in 0..cin {
                            for kd in 0..3 {
                                for kh in 0..3 {
                                    for kw in 0..3 {
                                        let (a, bb, e) = (
                                            (z * stride + kd) as isize - 1,
                                            (y * stride + kh) as isize - 1,
                                            (xx * stride + kw) as isize - 1,
                                        );
                                        if a < 0
                                            || bb < 0
                                            || e < 0
                                            || a >= d as isize
                                            || bb >= h as isize
                                            || e >= w as isize
                                        {
                                            continue;
                                        }
                                        let v = x[((i * d + a as usize) * h + bb as usize) * w + e as usize];
                                        acc += f64::from(wt[(((o * cin + i) * 3 + kd) * 3 + kh) * 3 + kw])
                                            * f64::from(v);
                                    }
                                }
                            }
                        }
                        out[((o * od + z) * oh + y) * ow + xx] = acc.max(0.0);
                    }
                }
            }
        }
        out
    }

    /// ReLU(conv_transpose3d) `[cin][cout][3][3][3]` (stride 2, padding 1, output padding 1) of
    /// `x` `[cin][d][h][w]`, in f64, by scattering.
    fn deconv3d(x: &[f32], cin: usize, (d, h, w): (usize, usize, usize), wt: &[f32], b: &[f32]) -> Vec<f64> {
        let cout = b.len();
        let (od, oh, ow) = (2 * d, 2 * h, 2 * w);
        let mut t = vec![0f64; cout * od * oh * ow];
        for i in 0..cin {
            for z in 0..d {
                for y in 0..h {
                    for xx in 0..w {
                        let v = f64::from(x[((i * d + z) * h + y) * w + xx]);
                        for o in 0..cout {
                            for kd in 0..3 {
                                for kh in 0..3 {
                                    for kw in 0..3 {
                                        let (a, bb, e) = (2 * z + kd, 2 * y + kh, 2 * xx + kw);
                                        if a == 0 || bb == 0 || e == 0 || a > od || bb > oh || e > ow {
                                            continue;
                                        }
                                        t[((o * od + a - 1) * oh + bb - 1) * ow + e - 1] +=
                                            v * f64::from(wt[(((i * cout + o) * 3 + kd) * 3 + kh) * 3 + kw]);
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        let n = od * oh * ow;
        t.iter().enumerate().map(|(k, v)| (v + f64::from(b[k / n])).max(0.0)).collect()
    }

    fn vol(pool: &Pool, x: &[f32], c: usize, dims: (usize, usize, usize)) -> Vol {
        let (d, h, w) = dims;
        let mut v = Vol::new(pool, c, dims);
        v.p.rows_mut().for_each(|(pl, y, row)| {
            let (s, ch) = (pl / c, pl % c);
            if (1..=d).contains(&s) {
                row.copy_from_slice(&x[((ch * d + s - 1) * h + y) * w..][..w]);
            }
        });
        v
    }

    fn close(got: &[f32], want: &[f64], what: &str) {
        assert_eq!(got.len(), want.len(), "{what}");
        for (i, (a, b)) in got.iter().zip(want).enumerate() {
            assert!((f64::from(*a) - b).abs() < 1e-4, "{what} {i}: {a} vs {b}");
        }
    }

    #[test]
    fn layers_match_the_definitions() {
        // Widths that leave partial vectors (w/2 = 5, 17, 21), several depths.
        let pool = Pool::default();
        let mut st = 99u32;
        for (isa, (d, h, w)) in
            Isa::here().into_iter().flat_map(|isa| [(2, 6, 10), (4, 10, 34), (6, 8, 42)].map(|s| (isa, s)))
        {
            let (cin, cout) = (5, 7);
            let x = random(cin * d * h * w, &mut st);
            let wt = random(cout * cin * 27, &mut st);
            let b = random(cout, &mut st);
            // Stride 1.
            let cw = ConvWeights::new(&wt, cout, cin * 3, 3, Some(&b)).unwrap().with_relu();
            let got = same(&vol(&pool, &x, cin, (d, h, w)), &cw, isa, &pool).unwrap().to_dense(&pool);
            close(&got, &conv3d(&x, cin, (d, h, w), &wt, &b, 1), &format!("{isa} same"));
            let mut fast = cw.clone();
            fast.use_winograd3d(true).unwrap();
            let got = same(&vol(&pool, &x, cin, (d, h, w)), &fast, isa, &pool).unwrap().to_dense(&pool);
            close(&got, &conv3d(&x, cin, (d, h, w), &wt, &b, 1), &format!("{isa} same, 3D Winograd"));
            // Stride 2.
            let cw = ConvWeights::rect(&polyphase(&wt, cout, cin), cout, cin * 12, (2, 2), Some(&b))
                .unwrap()
                .with_relu();
            let dense = |c: usize, s: usize, y: usize| &x[((c * d + s) * h + y) * w..][..w];
            let got = down(dense, (d, h, w), &cw, isa, &pool).unwrap().to_dense(&pool);
            close(&got, &conv3d(&x, cin, (d, h, w), &wt, &b, 2), &format!("{isa} down"));
            // Transposed, plus a skip of the output size.
            let (dc, hc, wc) = (d / 2, h / 2, w / 2);
            let xc = random(cin * dc * hc * wc, &mut st);
            let wt = random(cin * cout * 27, &mut st);
            let skip = random(cout * d * h * w, &mut st);
            let classes = head::transposed_classes(&wt, &vec![1.0; cout], &b, cin).unwrap();
            let got = up(
                &vol(&pool, &xc, cin, (dc, hc, wc)),
                &classes,
                &vol(&pool, &skip, cout, (d, h, w)),
                isa,
                &pool,
            )
            .unwrap()
            .to_dense(&pool);
            let want: Vec<f64> = deconv3d(&xc, cin, (dc, hc, wc), &wt, &b)
                .iter()
                .zip(&skip)
                .map(|(a, s)| a + f64::from(*s))
                .collect();
            close(&got, &want, &format!("{isa} up"));
        }
    }
}

#[cfg(test)]
mod speed {
    use super::*;

    /// The stride-1 layers alone, direct and 3D Winograd alternating, on one thread, best of
    /// 9 rounds (ignored; `cargo test --release --lib same_speed -- --ignored --nocapture`).
    #[test]
    #[ignore]
    fn same_speed() {
        let pool = Pool::default();
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        // conv0 (8, 16, 32 -> 8 on the cost volume), conv2, conv4, conv6 at 640x512, stages 3,
        // 2 and 1 (1/1, 1/2 and 1/4 of the sides).
        for (cin, c, dims) in [
            (8, 8, (8, 512, 640)),
            (16, 8, (32, 256, 320)),
            (32, 8, (48, 128, 160)),
            (16, 16, (4, 256, 320)),
            (16, 16, (16, 128, 160)),
            (16, 16, (24, 64, 80)),
            (32, 32, (2, 128, 160)),
            (32, 32, (8, 64, 80)),
            (32, 32, (12, 32, 40)),
            (64, 64, (1, 64, 80)),
            (64, 64, (4, 32, 40)),
            (64, 64, (6, 16, 20)),
        ] {
            let (d, h, w) = dims;
            let x: Vec<f32> = (0..cin * d * h * w).map(|i| ((i * 7) % 13) as f32 * 0.1 - 0.6).collect();
            let wt: Vec<f32> = (0..c * cin * 27).map(|i| ((i * 5) % 11) as f32 * 0.01 - 0.05).collect();
            let direct = ConvWeights::new(&wt, c, cin * 3, 3, Some(&vec![0.1; c])).unwrap().with_relu();
            let mut fast = direct.clone();
            fast.use_winograd3d(true).unwrap();
            let mut rows = direct.clone();
            rows.use_fast(4).unwrap();
            let src = tests_vol(&pool, &x, cin, dims);
            for isa in Isa::here().into_iter().filter(|i| i.is_vector()) {
                let mut best = [f64::INFINITY; 3];
                let mut outs: Vec<Vec<f32>> = Vec::new();
                for round in 0..9 {
                    for (k, wts) in [&direct, &fast, &rows].into_iter().enumerate() {
                        let t = std::time::Instant::now();
                        let v = one.install(|| same(&src, wts, isa, &pool)).unwrap();
                        best[k] = best[k].min(t.elapsed().as_secs_f64());
                        if round == 0 {
                            outs.push(v.to_dense(&pool));
                        }
                        v.recycle(&pool);
                    }
                }
                // Each fast form's error against direct, relative to direct's largest value.
                let top = outs[0].iter().fold(0f32, |m, v| m.max(v.abs())) as f64;
                for (name, o) in [("3D Winograd", &outs[1]), ("F(4,3) rows", &outs[2])] {
                    let diff: Vec<f64> =
                        o.iter().zip(&outs[0]).map(|(a, b)| f64::from(a - b).abs()).collect();
                    let max = diff.iter().fold(0f64, |m, v| m.max(*v));
                    let rms = (diff.iter().map(|v| v * v).sum::<f64>() / diff.len() as f64).sqrt();
                    eprintln!(
                        "  {name} vs direct: max {:.2e}, rms {:.2e} of the largest output",
                        max / top,
                        rms / top
                    );
                }
                eprintln!(
                    "{isa} {cin}->{c} {d}x{h}x{w}: direct {:.2} ms, 3D Winograd {:.2} ms ({:.2}x), F(4,3) rows {:.2} ms ({:.2}x)",
                    best[0] * 1e3,
                    best[1] * 1e3,
                    best[0] / best[1],
                    best[2] * 1e3,
                    best[0] / best[2]
                );
            }
        }
    }

    /// `x` `[c][d][h][w]` as a [`Vol`].
    fn tests_vol(pool: &Pool, x: &[f32], c: usize, (d, h, w): (usize, usize, usize)) -> Vol {
        let mut v = Vol::new(pool, c, (d, h, w));
        v.p.rows_mut().for_each(|(pl, y, row)| {
            let (s, ch) = (pl / c, pl % c);
            if (1..=d).contains(&s) {
                row.copy_from_slice(&x[((ch * d + s - 1) * h + y) * w..][..w]);
            }
        });
        v
    }

    /// Each layer's time on random weights, at the 640x512 stage 3 (`d, h, w` below; edit them
    /// for other sides: the library and its tests read no environment).
    #[test]
    #[ignore]
    fn body_speed() {
        let (d, h, w) = (8, 256, 320);
        let mut st = 5u32;
        let mut rnd = |n: usize| {
            (0..n)
                .map(|_| {
                    st = st.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                    (st >> 8) as f32 / (1u32 << 24) as f32 - 0.5
                })
                .collect::<Vec<f32>>()
        };
        let mut map = TensorMap::new();
        for (k, a, b) in [
            (1, 16, 8),
            (2, 16, 16),
            (3, 32, 16),
            (4, 32, 32),
            (5, 64, 32),
            (6, 64, 64),
            (7, 64, 32),
            (9, 32, 16),
        ] {
            let bias = if k == 7 || k == 9 { b } else { a };
            map.insert(format!("stage1.conv{k}.weight"), (vec![a, b, 3, 3, 3], rnd(a * b * 27)));
            map.insert(format!("stage1.conv{k}.bias"), (vec![bias], rnd(bias)));
        }
        map.insert("stage1.head".into(), (vec![head::HEAD_LEN], rnd(head::HEAD_LEN)));
        let fp32 = Body::load(&map, 1).unwrap();
        let mut bf16 = Body::load(&map, 1).unwrap();
        let mut wino1 = Body::load(&map, 1).unwrap();
        wino1.use_fast(&[(4, 4), (6, 4)]).unwrap();
        let mut wino3 = Body::load(&map, 1).unwrap();
        wino3.use_winograd3d(&[2, 4, 6]).unwrap();
        let mut runs = vec![("fp32", &fp32), ("fast1d", &wino1), ("wino3d", &wino3)];
        if let Some(cpu) = crate::native::Bf16::here() {
            bf16.use_bf16(cpu, &[1, 2, 3, 4, 5, 6, 7, 9, 11]);
            runs.push(("bf16", &bf16));
        }
        let skip = rnd(8 * d * h * w);
        let pool = Pool::default();
        // Alternating, three rounds; bf16 at the best level only.
        let cases = (0..3).flat_map(|_| {
            Isa::here().into_iter().flat_map(|isa| runs.iter().map(move |r| (isa, *r))).collect::<Vec<_>>()
        });
        for (isa, (name, body)) in cases.filter(|(isa, (name, _))| *name != "bf16" || *isa == Isa::best()) {
            let t = std::time::Instant::now();
            let dense = |c: usize, s: usize, y: usize| &skip[((c * d + s) * h + y) * w..][..w];
            let c1 = down(dense, (d, h, w), &body.down[0], isa, &pool).unwrap();
            let t1 = t.elapsed().as_secs_f64();
            let c2 = same(&c1, &body.same[0], isa, &pool).unwrap();
            let t2 = t.elapsed().as_secs_f64();
            let c3 = down(|c, s, y| c2.row(c, s, y), c2.dims(), &body.down[1], isa, &pool).unwrap();
            let c4 = same(&c3, &body.same[1], isa, &pool).unwrap();
            let t4 = t.elapsed().as_secs_f64();
            let c5 = down(|c, s, y| c4.row(c, s, y), c4.dims(), &body.down[2], isa, &pool).unwrap();
            let c6 = same(&c5, &body.same[2], isa, &pool).unwrap();
            let t6 = t.elapsed().as_secs_f64();
            let x7 = up(&c6, &body.up[0], &c4, isa, &pool).unwrap();
            let t7 = t.elapsed().as_secs_f64();
            let x9 = up(&x7, &body.up[1], &c2, isa, &pool).unwrap();
            let t9 = t.elapsed().as_secs_f64();
            let dense = x9.to_dense(&pool);
            let tt = t.elapsed().as_secs_f64();
            eprintln!(
                "{isa} {name}: conv1 {:.1} conv2 {:.1} conv3+4 {:.1} conv5+6 {:.1} conv7 {:.1} conv9 {:.1} dense {:.1} ms",
                t1 * 1e3,
                (t2 - t1) * 1e3,
                (t4 - t2) * 1e3,
                (t6 - t4) * 1e3,
                (t7 - t6) * 1e3,
                (t9 - t7) * 1e3,
                (tt - t9) * 1e3
            );
            for v in [c1, c2, c3, c4, c5, c6, x7, x9] {
                v.recycle(&pool);
            }
            pool.put(dense);
        }
    }
}
