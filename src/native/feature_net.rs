//! The feature network (spec section 3) computed natively with [`crate::native::conv`], from the weights
//! of the export's `kernel_weights` graph. It computes what `feature_stem` + `feature_tail`
//! compute, without ONNX Runtime's layout reorders and elementwise passes around every dynamic
//! convolution: the softmax weighting of the kernel branches, instance norm and activation each
//! take one pass over a row.

use std::collections::HashMap;

use ndarray::{Array2, ArrayView3};
use rayon::prelude::*;

use crate::engine::buffers::Pool;
use crate::error::{Error, Result};
use crate::native::conv::{conv, conv_serial, ConvInput, ConvOutput, ConvWeights, Padded, SlabLayout};
pub(crate) use crate::native::simd::exp;

/// Named weight tensors: shape and values.
pub type TensorMap = HashMap<String, (Vec<usize>, Vec<f32>)>;

/// Tensor `name` of `kernel_weights`, or an error saying to re-export.
pub(crate) fn tensor<'a>(map: &'a TensorMap, name: &str) -> Result<&'a (Vec<usize>, Vec<f32>)> {
    map.get(name).ok_or_else(|| {
        Error::Model(format!(
            "kernel_weights has no tensor {name}; re-export the models with `python -m cdsmvs.export`"
        ))
    })
}

/// A dynamic convolution (spec section 3) with each kernel size's attention and feature
/// convolutions merged into one of `3 + cout` outputs.
#[derive(Debug, Clone)]
struct DynLayer {
    cout: usize,
    merged: Vec<ConvWeights>,
    /// `[4][K]` and `[4]`: the first 1x1 convolution with its batch norm folded in.
    hidden_w: Vec<f32>,
    hidden_b: Vec<f32>,
    /// `[K'][4]` with `1/T` folded in; `K' = 1` holds `l0 - l1` when `K = 2`.
    logits: Vec<f32>,
}

impl DynLayer {
    fn load(map: &TensorMap, name: &str) -> Result<Self> {
        let mut merged = Vec::new();
        while let Some((shape, w)) = map.get(&format!("{name}.merged{}.weight", merged.len())) {
            let (_, b) = tensor(map, &format!("{name}.merged{}.bias", merged.len()))?;
            if shape.len() != 4 || shape[2] != shape[3] || shape[2] % 2 == 0 || shape[0] < 4 {
                return Err(Error::Model(format!("kernel_weights {name}: merged weight of shape {shape:?}")));
            }
            merged.push(ConvWeights::new(w, shape[0], shape[1], shape[2], Some(b))?);
        }
        let k = merged.len();
        let (hs, hidden_w) = tensor(map, &format!("{name}.hidden.weight"))?;
        let (_, hidden_b) = tensor(map, &format!("{name}.hidden.bias"))?;
        let (ls, logits) = tensor(map, &format!("{name}.logits.weight"))?;
        let cout = merged.first().map_or(0, |m| m.cout - 3);
        let k_out = if k == 2 { 1 } else { k };
        if !(2..=3).contains(&k)
            || merged.iter().any(|m| m.cout != cout + 3 || m.cin != merged[0].cin)
            || hs != &[4, k]
            || hidden_b.len() != 4
            || ls != &[k_out, 4]
        {
            return Err(Error::Model(format!(
                "kernel_weights {name}: {k} kernels, hidden {hs:?}, logits {ls:?} do not form a dynamic convolution"
            )));
        }
        Ok(Self {
            cout,
            merged,
            hidden_w: hidden_w.clone(),
            hidden_b: hidden_b.clone(),
            logits: logits.clone(),
        })
    }

    fn cin(&self) -> usize {
        self.merged[0].cin
    }

    /// Widest border the branches need.
    fn pad(&self) -> usize {
        self.merged.iter().map(|m| (m.kh - 1) / 2).max().unwrap_or(0)
    }

    /// Each kernel size's merged convolution of `input`: `K` buffers of `[3 + cout][h][w]`.
    fn branches(&self, input: &Padded, pool: &Pool) -> Result<Vec<Vec<f32>>> {
        let (h, w) = (input.h, input.w);
        self.merged
            .iter()
            .map(|m| {
                let first = -((m.kh as isize - 1) / 2);
                let mut out = pool.dirty(m.cout * h * w);
                let planes = (0..m.cout).map(|o| o * h * w).collect();
                conv(&input.input(first)?, m, h, w, ConvOutput { data: &mut out, planes, stride: w })?;
                Ok(out)
            })
            .collect()
    }
}

/// A 3x3 stride-2 convolution (pad 1) as a stride-1 2x2 convolution over the input's four
/// polyphase planes (even/odd rows x even/odd columns), so the same kernel computes it.
#[derive(Debug, Clone)]
struct Downsample {
    weights: ConvWeights,
}

impl Downsample {
    fn load(map: &TensorMap, name: &str) -> Result<Self> {
        let (shape, w) = tensor(map, name)?;
        if shape.len() != 4 || shape[2] != 3 || shape[3] != 3 {
            return Err(Error::Model(format!(
                "kernel_weights {name}: shape {shape:?}, want [cout, cin, 3, 3]"
            )));
        }
        let (cout, cin) = (shape[0], shape[1]);
        let packed = polyphase_weights(w, cout, cin);
        Ok(Self { weights: ConvWeights::new(&packed, cout, cin * 4, 2, None)? })
    }

    /// `[cout][h/2][w/2]` of `input` (even `h`, `w`).
    fn run(&self, input: &Padded, pool: &Pool) -> Result<Vec<f32>> {
        let (c, h2, w2) = (input.c, input.h / 2, input.w / 2);
        let mut phases = Padded::bordered_in(pool, c * 4, h2, w2, 1);
        phases.rows_mut().for_each(|(p, y, row)| {
            let (i, a, b) = (p / 4, (p / 2) % 2, p % 2);
            let src = input.row(i, 2 * y + a);
            for (x, v) in row.iter_mut().enumerate() {
                *v = src[2 * x + b];
            }
        });
        let cout = self.weights.cout;
        let mut out = pool.dirty(cout * h2 * w2);
        let planes = (0..cout).map(|o| o * h2 * w2).collect();
        conv(&phases.input(-1)?, &self.weights, h2, w2, ConvOutput { data: &mut out, planes, stride: w2 })?;
        phases.recycle(pool);
        Ok(out)
    }
}

/// `[cout][cin][3][3]` as `[cout][ci * 4 + phase][2][2]`: a stride-2 3x3 kernel (padding 1)
/// over the four polyphase planes (phase `a * 2 + b`: rows of parity `a`, columns of parity
/// `b`) with taps at offsets -1 and 0. A 3D kernel `[cout][cin][3][3][3]` is `cin * 3` planes.
pub(crate) fn polyphase_weights(w: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    // Phase a's tap t (offset t - 1 in phase rows) <- original tap; None = no tap.
    let k = |a: usize, t: usize| match (a, t) {
        (0, 1) => Some(1),
        (1, 0) => Some(0),
        (1, 1) => Some(2),
        _ => None,
    };
    let mut packed = vec![0f32; cout * cin * 4 * 4];
    for o in 0..cout {
        for i in 0..cin {
            for ph in 0..4 {
                for ty in 0..2 {
                    for tx in 0..2 {
                        if let (Some(y), Some(x)) = (k(ph >> 1, ty), k(ph & 1, tx)) {
                            packed[((o * cin * 4 + i * 4 + ph) * 2 + ty) * 2 + tx] =
                                w[((o * cin + i) * 3 + y) * 3 + x];
                        }
                    }
                }
            }
        }
    }
    packed
}

/// `ConvBlock(1x1)(cat(nearest_up2(coarse), fine))`, the coarse part convolved at its own size.
#[derive(Debug, Clone)]
struct Inner {
    coarse: ConvWeights,
    fine: ConvWeights,
}

impl Inner {
    fn load(map: &TensorMap, name: &str, coarse_c: usize) -> Result<Self> {
        let (shape, w) = tensor(map, name)?;
        if shape.len() != 2 || shape[1] <= coarse_c {
            return Err(Error::Model(format!("kernel_weights {name}: shape {shape:?}")));
        }
        let (cout, cin) = (shape[0], shape[1]);
        let split = |lo: usize, hi: usize| -> Vec<f32> {
            (0..cout).flat_map(|o| w[o * cin + lo..o * cin + hi].iter().copied()).collect()
        };
        Ok(Self {
            coarse: ConvWeights::new(&split(0, coarse_c), cout, coarse_c, 1, None)?,
            fine: ConvWeights::new(&split(coarse_c, cin), cout, cin - coarse_c, 1, None)?,
        })
    }

    /// Pre-normalisation output `[h][cout][w]` (row-major, as [`combine`] writes).
    fn run(&self, coarse: &Padded, fine: &Padded, pool: &Pool) -> Result<Vec<f32>> {
        let (h, w) = (fine.h, fine.w);
        let (hc, wc) = (coarse.h, coarse.w);
        if hc * 2 != h || wc * 2 != w {
            return Err(Error::Model(format!("inner block: {hc}x{wc} does not upsample to {h}x{w}")));
        }
        let cout = self.fine.cout;
        let one = |input: &Padded, wt: &ConvWeights, h: usize, w: usize| -> Result<Vec<f32>> {
            let mut out = pool.dirty(cout * h * w);
            let planes = (0..cout).map(|o| o * h * w).collect();
            conv(&input.input(0)?, wt, h, w, ConvOutput { data: &mut out, planes, stride: w })?;
            Ok(out)
        };
        let c = one(coarse, &self.coarse, hc, wc)?;
        let f = one(fine, &self.fine, h, w)?;
        let mut out = pool.dirty(h * cout * w);
        out.par_chunks_mut(cout * w).enumerate().for_each(|(y, row)| {
            for (o, r) in row.chunks_exact_mut(w).enumerate() {
                let fr = &f[(o * h + y) * w..(o * h + y + 1) * w];
                let cr = &c[(o * hc + y / 2) * wc..(o * hc + y / 2 + 1) * wc];
                for (x, v) in r.iter_mut().enumerate() {
                    *v = cr[x / 2] + fr[x];
                }
            }
        });
        pool.put(c);
        pool.put(f);
        Ok(out)
    }
}

/// The native feature network.
#[derive(Debug, Clone)]
pub struct FeatureNet {
    conv00: DynLayer,
    conv01: DynLayer,
    down1: Downsample,
    conv10: DynLayer,
    conv11: DynLayer,
    down2: Downsample,
    conv20: DynLayer,
    conv21: DynLayer,
    out1: DynLayer,
    inner1: Inner,
    out2: DynLayer,
    inner2: Inner,
    out3: DynLayer,
}

/// The first layer's branches of one image (see [`FeatureNet::stem`]).
pub struct Stem {
    h: usize,
    w: usize,
    branches: Vec<Vec<f32>>,
}

impl Stem {
    /// Return the buffers to `pool`.
    pub fn recycle(self, pool: &Pool) {
        self.branches.into_iter().for_each(|b| pool.put(b));
    }
}

/// One image's features: per stage `C` planes of `Hs x Ws` and `|NC|` `[Hs][Ws]` (empty when
/// not asked for).
pub struct Features {
    pub features: [Padded; 3],
    pub curvature: [Array2<f32>; 3],
}

impl Features {
    /// Return the maps' buffers to `pool` (the caller copies them into its own layouts).
    pub fn recycle(self, pool: &Pool) {
        self.features.into_iter().for_each(|p| p.recycle(pool));
    }
}

impl FeatureNet {
    /// From the tensors of `kernel_weights` (see `cdsmvs.export.kernel_weights`).
    pub fn from_tensors(map: &TensorMap) -> Result<Self> {
        let net = Self {
            conv00: DynLayer::load(map, "conv00")?,
            conv01: DynLayer::load(map, "conv01")?,
            down1: Downsample::load(map, "downsample1.weight")?,
            conv10: DynLayer::load(map, "conv10")?,
            conv11: DynLayer::load(map, "conv11")?,
            down2: Downsample::load(map, "downsample2.weight")?,
            conv20: DynLayer::load(map, "conv20")?,
            conv21: DynLayer::load(map, "conv21")?,
            out1: DynLayer::load(map, "out1")?,
            inner1: Inner::load(map, "inner1.weight", 32)?,
            out2: DynLayer::load(map, "out2")?,
            inner2: Inner::load(map, "inner2.weight", 16)?,
            out3: DynLayer::load(map, "out3")?,
        };
        let chain = [
            (net.conv00.cin(), 3),
            (net.conv01.cin(), net.conv00.cout),
            (net.down1.weights.cin, 4 * net.conv01.cout),
            (net.conv10.cin(), net.down1.weights.cout),
            (net.conv11.cin(), net.conv10.cout),
            (net.down2.weights.cin, 4 * net.conv11.cout),
            (net.conv20.cin(), net.down2.weights.cout),
            (net.conv21.cin(), net.conv20.cout),
            (net.out1.cin(), net.conv21.cout),
            (net.inner1.coarse.cin, net.conv21.cout),
            (net.inner1.fine.cin, net.conv11.cout),
            (net.out2.cin(), net.inner1.fine.cout),
            (net.inner2.coarse.cin, net.out2.cout),
            (net.inner2.fine.cin, net.conv01.cout),
            (net.out3.cin(), net.inner2.fine.cout),
        ];
        if let Some(i) = chain.iter().position(|(a, b)| a != b) {
            return Err(Error::Model(format!(
                "kernel_weights: layer {} of the feature network takes {} channels but gets {}",
                i, chain[i].0, chain[i].1
            )));
        }
        Ok(net)
    }

    /// The first layer's convolutions of a half-resolution image `[3][h][w]` (`h`, `w`
    /// multiples of 4). They depend on the image alone: a reference view's is shared by its pairs.
    pub fn stem(&self, image: ArrayView3<f32>, pool: &Pool) -> Result<Stem> {
        let (c, h, w) = image.dim();
        if c != 3 || h % 4 != 0 || w % 4 != 0 || h == 0 || w == 0 {
            return Err(Error::Model(format!(
                "the feature network takes [3, h, w] with h and w multiples of 4, got [{c}, {h}, {w}]"
            )));
        }
        let mut input = Padded::bordered_in(pool, 3, h, w, self.conv00.pad());
        input.rows_mut().for_each(|(i, y, row)| {
            for (v, s) in row.iter_mut().zip(image.slice(ndarray::s![i, y, ..])) {
                *v = *s;
            }
        });
        let branches = self.conv00.branches(&input, pool)?;
        input.recycle(pool);
        Ok(Stem { h, w, branches })
    }

    /// The rest of the network for one pair: `stem` weighted by the epipole `[x, y, w]`
    /// (half-resolution homogeneous), then every further layer. `want_curvature` also returns
    /// `|NC|` (only reference copies need it).
    pub fn tail(
        &self,
        stem: &Stem,
        epipole: [f32; 3],
        want_curvature: bool,
        pool: &Pool,
    ) -> Result<Features> {
        let (h, w) = (stem.h, stem.w);
        let (h1, w1, h2, w2) = (h / 2, w / 2, h / 4, w / 4);
        let e = epipole;
        let mut x = Padded::bordered_in(pool, self.conv00.cout, h, w, self.conv01.pad());
        let (y, nc, stats) =
            dyn_rows(&self.conv00, Branches::Whole(&stem.branches), h, w, e, 0, false, pool)?;
        normalise(&y, &stats, h, w, Act::Leaky, &mut x);
        pool.put(y);
        pool.put(nc);

        let c01 = self.dyn_block(&self.conv01, x, e, 0, 0, pool)?;
        let mut x = Padded::bordered_in(pool, self.down1.weights.cout, h1, w1, self.conv10.pad());
        let y = self.down1.run(&c01, pool)?;
        block_planes(&y, h1, w1, &mut x);
        pool.put(y);
        let x = self.dyn_block(&self.conv10, x, e, 1, self.conv11.pad(), pool)?;
        let c11 = self.dyn_block(&self.conv11, x, e, 1, 0, pool)?;
        let mut x = Padded::bordered_in(pool, self.down2.weights.cout, h2, w2, self.conv20.pad());
        let y = self.down2.run(&c11, pool)?;
        block_planes(&y, h2, w2, &mut x);
        pool.put(y);
        let x = self.dyn_block(&self.conv20, x, e, 2, self.conv21.pad(), pool)?;
        let c21 = self.dyn_block(&self.conv21, x, e, 2, self.out1.pad(), pool)?;

        let (f1, nc1) = self.out_layer(&self.out1, &c21, e, 2, want_curvature, pool)?;
        let mut x = Padded::bordered_in(pool, self.inner1.fine.cout, h1, w1, self.out2.pad());
        let y = self.inner1.run(&c21, &c11, pool)?;
        block(&y, self.inner1.fine.cout, h1, w1, Act::Leaky, &mut x);
        pool.put(y);
        c21.recycle(pool);
        c11.recycle(pool);
        let (f2, nc2) = self.out_layer(&self.out2, &x, e, 1, want_curvature, pool)?;
        x.recycle(pool);
        let mut x = Padded::bordered_in(pool, self.inner2.fine.cout, h, w, self.out3.pad());
        let y = self.inner2.run(&f2, &c01, pool)?;
        block(&y, self.inner2.fine.cout, h, w, Act::Leaky, &mut x);
        pool.put(y);
        c01.recycle(pool);
        let (f3, nc3) = self.out_layer(&self.out3, &x, e, 0, want_curvature, pool)?;
        x.recycle(pool);
        Ok(Features { features: [f1, f2, f3], curvature: [nc1, nc2, nc3] })
    }

    /// `block(dyn(x))` into a new buffer with border `pad` (`x` goes back to the pool).
    fn dyn_block(
        &self,
        layer: &DynLayer,
        x: Padded,
        epi: [f32; 3],
        level: u32,
        pad: usize,
        pool: &Pool,
    ) -> Result<Padded> {
        let (h, w) = (x.h, x.w);
        let (y, nc, stats) = dyn_rows(layer, Branches::Of(&x), h, w, epi, level, false, pool)?;
        x.recycle(pool);
        let mut out = Padded::bordered_in(pool, layer.cout, h, w, pad);
        normalise(&y, &stats, h, w, Act::Leaky, &mut out);
        pool.put(y);
        pool.put(nc);
        Ok(out)
    }

    /// `tanh(instance_norm(dyn(x)))` (border 0) and `|NC|` (empty unless `want_nc`).
    fn out_layer(
        &self,
        layer: &DynLayer,
        x: &Padded,
        epi: [f32; 3],
        level: u32,
        want_nc: bool,
        pool: &Pool,
    ) -> Result<(Padded, Array2<f32>)> {
        let (h, w) = (x.h, x.w);
        let (y, nc, stats) = dyn_rows(layer, Branches::Of(x), h, w, epi, level, want_nc, pool)?;
        let mut out = Padded::bordered_in(pool, layer.cout, h, w, 0);
        normalise(&y, &stats, h, w, Act::Tanh, &mut out);
        pool.put(y);
        let abs = if want_nc {
            Array2::from_shape_vec((h, w), nc.iter().map(|v| v.abs()).collect())
                .map_err(|e| Error::Model(format!("curvature map: {e}")))?
        } else {
            Array2::zeros((0, 0))
        };
        pool.put(nc);
        Ok((out, abs))
    }
}

/// Bytes of branch outputs one band of rows may hold (about half of a core's L2 cache).
const BAND_BYTES: usize = 512 << 10;

/// Where a dynamic layer's branch outputs come from.
enum Branches<'a> {
    /// Convolve this input, band by band.
    Of(&'a Padded),
    /// Computed beforehand over the whole image (the stem's, shared by a view's pairs).
    Whole(&'a [Vec<f32>]),
}

/// Count, mean and sum of squared deviations of a run of values (merged in a fixed order, so
/// the statistics do not depend on the schedule).
#[derive(Clone, Copy, Default)]
struct Moments {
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
type DynRows = (Vec<f32>, Vec<f32>, Vec<(f32, f32)>);

/// A dynamic convolution (spec section 3) before its instance norm: per pixel the curvatures
/// from the direction field, the attention weights (softmax at the folded temperature), then
/// `sum_k w_k * conv_k` as `[h][cout][w]`, `NC = sum_k w_k * curv_k` as `[h][w]` (unspecified
/// unless `want_nc`) and per channel the instance norm's `(mean, 1 / sqrt(var + eps))`.
/// Branches of an input are convolved and combined one band of rows at a time, sized to stay
/// in L2, so they never exist as whole maps (three of them were most of the memory traffic).
#[allow(clippy::too_many_arguments)]
fn dyn_rows(
    layer: &DynLayer,
    src: Branches<'_>,
    h: usize,
    w: usize,
    epi: [f32; 3],
    level: u32,
    want_nc: bool,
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
                        conv_serial(&x.input_from(y0, first)?, m, bh, w, o)?;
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
                    with_avx512!(job.row::<2>(y0 + r, row, ncr, &mut scratch))
                } else {
                    with_avx512!(job.row::<3>(y0 + r, row, ncr, &mut scratch))
                }
                for (m, r) in moments.iter_mut().zip(row.chunks_exact(w)) {
                    *m = m.merge(with_avx512!(Moments::of(r)));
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

struct CombineJob<'a> {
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
enum Act {
    Leaky,
    Tanh,
}

/// Instance norm (no affine, eps 1e-5) and the activation, of `[h][c][w]` rows into `dst`'s
/// interior.
fn block(src: &[f32], c: usize, h: usize, w: usize, act: Act, dst: &mut Padded) {
    let stats = stats_by(c, h, |y, o| &src[(y * c + o) * w..(y * c + o + 1) * w]);
    dst.rows_mut().for_each(|(o, y, row)| {
        with_avx512!(apply(&src[(y * c + o) * w..(y * c + o + 1) * w], stats[o], act, row))
    });
}

/// Instance norm with the statistics given and the activation, of `[h][c][w]` rows into
/// `dst`'s interior.
fn normalise(src: &[f32], stats: &[(f32, f32)], h: usize, w: usize, act: Act, dst: &mut Padded) {
    let c = stats.len();
    debug_assert_eq!(src.len(), h * c * w);
    dst.rows_mut().for_each(|(o, y, row)| {
        with_avx512!(apply(&src[(y * c + o) * w..(y * c + o + 1) * w], stats[o], act, row))
    });
}

/// [`block`] (LeakyReLU) of planes `[c][h][w]`.
fn block_planes(src: &[f32], h: usize, w: usize, dst: &mut Padded) {
    let c = dst.c;
    let stats = stats_by(c, h, |y, o| &src[(o * h + y) * w..(o * h + y + 1) * w]);
    dst.rows_mut().for_each(|(o, y, row)| {
        with_avx512!(apply(&src[(o * h + y) * w..(o * h + y + 1) * w], stats[o], Act::Leaky, row))
    });
}

/// Sum of a row in 16 float32 lanes (rows are short; the rows' sums are then added in f64, so
/// the statistics stay at least as accurate as torch's).
#[inline(always)]
fn lane_sum(r: &[f32], f: impl Fn(f32) -> f32) -> f64 {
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
fn stats_by<'a>(c: usize, h: usize, row: impl Fn(usize, usize) -> &'a [f32] + Sync) -> Vec<(f32, f32)> {
    (0..c)
        .into_par_iter()
        .map(|o| (0..h).fold(Moments::default(), |m, y| m.merge(with_avx512!(Moments::of(row(y, o))))).norm())
        .collect()
}

#[inline(always)]
fn apply(src: &[f32], (mean, inv): (f32, f32), act: Act, dst: &mut [f32]) {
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

/// Weights of the 3D U-Nets' first layers, `stage{s}.conv0` (batch norm folded in).
pub fn conv0_weights(map: &TensorMap, stage: usize) -> Result<ConvWeights> {
    let (shape, w) = tensor(map, &format!("stage{stage}.conv0.weight"))?;
    let (_, b) = tensor(map, &format!("stage{stage}.conv0.bias"))?;
    if shape.len() != 5 || shape[2..] != [3, 3, 3] {
        return Err(Error::Model(format!("kernel_weights stage{stage}.conv0.weight: shape {shape:?}")));
    }
    Ok(ConvWeights::new(w, shape[0], shape[1] * 3, 3, Some(b))?.with_relu())
}

/// `relu(conv0(cost))` (ReLU in the weights, see [`conv0_weights`]) of a slab laid out as `layout` says (`n = m + 2` hypotheses, the first
/// and last context; written by [`crate::engine::warp::accumulate_cost_padded`]); writes the `m` output
/// slices into `out` at `out[(o * d + k0 + j) * hw]` (`[8][d][hs][ws]`).
pub fn conv0_slab(
    weights: &ConvWeights,
    cost: &[f32],
    layout: SlabLayout,
    out: &mut [f32],
    d: usize,
    k0: usize,
) -> Result<()> {
    let SlabLayout { c, n, h: hs, w: ws, wp, rows } = layout;
    let hw = hs * ws;
    if cost.len() != layout.len()
        || c * 3 != weights.cin
        || n < 3
        || k0 + n - 2 > d
        || out.len() != weights.cout * d * hw
    {
        return Err(Error::Model(format!(
            "conv0 slab of {} values for {c} channels x {n} hypotheses of {hs}x{ws} into {} values",
            cost.len(),
            out.len()
        )));
    }
    for j in 0..n - 2 {
        let planes = (0..c).flat_map(|ci| (0..3).map(move |kd| layout.origin(j + kd, ci))).collect();
        let input = ConvInput::new(cost, planes, (rows, wp, c * wp), 1, -1)?;
        let planes = (0..weights.cout).map(|o| (o * d + k0 + j) * hw).collect();
        conv(&input, weights, hs, ws, ConvOutput { data: out, planes, stride: ws })?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_accurate() {
        for i in -870..880 {
            let x = i as f32 * 0.1;
            let (a, b) = (exp(x), x.exp());
            assert!((a - b).abs() <= 4e-7 * b, "exp({x}) = {a}, want {b}");
        }
    }
}

#[cfg(test)]
mod dyn_layers {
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
        for (k, cin, cout, h, w) in [(3, 3, 8, 20, 37), (2, 16, 16, 14, 18)] {
            let l = layer(k, cin, cout);
            let mut x = Padded::zeros(cin, h, w, l.pad());
            x.rows_mut().for_each(|(i, y, row)| {
                row.iter_mut().enumerate().for_each(|(j, v)| *v = ((i + 3 * y + j) % 11) as f32 * 0.1 - 0.5)
            });
            let branches = l.branches(&x, &pool).unwrap();
            let e = [7.0, -3.0, 1.0];
            let (y0, n0, s0) = dyn_rows(&l, Branches::Whole(&branches), h, w, e, 0, true, &pool).unwrap();
            let (y1, n1, s1) = dyn_rows(&l, Branches::Of(&x), h, w, e, 0, true, &pool).unwrap();
            assert_eq!(y0, y1, "K={k}: rows differ");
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
        for (k, cin, cout, h, w, reps) in [
            (3, 8, 8, 256, 320, 10),
            (2, 8, 8, 256, 320, 10),
            (2, 16, 16, 128, 160, 20),
            (2, 32, 32, 64, 80, 40),
        ] {
            let l = layer(k, cin, cout);
            let mut x = Padded::zeros(cin, h, w, l.pad());
            x.rows_mut().for_each(|(i, y, row)| {
                row.iter_mut().enumerate().for_each(|(j, v)| *v = ((i + 3 * y + j) % 11) as f32 * 0.1 - 0.5)
            });
            let branches = l.branches(&x, &pool).unwrap();
            let mut times = [0f64; 2];
            for (i, t) in times.iter_mut().enumerate() {
                let start = std::time::Instant::now();
                for _ in 0..reps {
                    let src = if i == 0 { Branches::Whole(&branches) } else { Branches::Of(&x) };
                    let (y, nc, _) = dyn_rows(&l, src, h, w, [100.0, 50.0, 1.0], 0, false, &pool).unwrap();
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
}
