//! The feature network (spec section 3) computed natively with [`crate::native::conv`], from the weights
//! of the export's `kernel_weights` graph. It computes what `feature_stem` + `feature_tail`
//! compute, without ONNX Runtime's layout reorders and elementwise passes around every dynamic
//! convolution: the softmax weighting of the kernel branches, instance norm and activation each
//! take one pass over a row.

use ndarray::{Array2, ArrayView3};
use rayon::prelude::*;

use crate::engine::buffers::Pool;
use crate::error::{Error, Result};
use crate::native::conv::{conv, ConvOutput, ConvWeights, Padded};
use crate::native::weights::{tensor, TensorMap};
use crate::native::{Bf16, Isa};

mod dynamic;
#[cfg(test)]
mod tests;

use dynamic::*;

/// Outputs of each merged branch that are the curvature convolution's `(a0, a1, a2)`.
const ATTENTION: usize = 3;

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
    fn branches(&self, input: &Padded, isa: Isa, pool: &Pool) -> Result<Vec<Vec<f32>>> {
        let (h, w) = (input.h, input.w);
        self.merged
            .iter()
            .map(|m| {
                let first = -((m.kh as isize - 1) / 2);
                let mut out = pool.dirty(m.cout * h * w);
                let planes = (0..m.cout).map(|o| o * h * w).collect();
                conv(isa, &input.input(first)?, m, h, w, ConvOutput { data: &mut out, planes, stride: w })?;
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
    fn run(&self, input: &Padded, isa: Isa, pool: &Pool) -> Result<Vec<f32>> {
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
        conv(
            isa,
            &phases.input(-1)?,
            &self.weights,
            h2,
            w2,
            ConvOutput { data: &mut out, planes, stride: w2 },
        )?;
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
    fn run(&self, coarse: &Padded, fine: &Padded, isa: Isa, pool: &Pool) -> Result<Vec<f32>> {
        let (h, w) = (fine.h, fine.w);
        let (hc, wc) = (coarse.h, coarse.w);
        if hc * 2 != h || wc * 2 != w {
            return Err(Error::Model(format!("inner block: {hc}x{wc} does not upsample to {h}x{w}")));
        }
        let cout = self.fine.cout;
        let one = |input: &Padded, wt: &ConvWeights, h: usize, w: usize| -> Result<Vec<f32>> {
            let mut out = pool.dirty(cout * h * w);
            let planes = (0..cout).map(|o| o * h * w).collect();
            conv(isa, &input.input(0)?, wt, h, w, ConvOutput { data: &mut out, planes, stride: w })?;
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

    /// Runs the convolutions of the layers named in `layers` (`conv00` .. `out3`,
    /// `downsample1`, `downsample2`, `inner1`, `inner2`) in bf16 (see
    /// [`ConvWeights::use_bf16`]), but the dynamic layers' curvature channels (the first
    /// `ATTENTION` of each branch: the attention's softmax at temperature 0.01 turns their
    /// rounding into other kernel choices).
    pub fn use_bf16(&mut self, cpu: Bf16, layers: &[&str]) {
        let on = |name: &str| layers.contains(&name);
        for (name, l) in [
            ("conv00", &mut self.conv00),
            ("conv01", &mut self.conv01),
            ("conv10", &mut self.conv10),
            ("conv11", &mut self.conv11),
            ("conv20", &mut self.conv20),
            ("conv21", &mut self.conv21),
            ("out1", &mut self.out1),
            ("out2", &mut self.out2),
            ("out3", &mut self.out3),
        ] {
            if on(name) {
                l.merged.iter_mut().for_each(|m| m.use_bf16(cpu, ATTENTION));
            }
        }
        for (name, d) in [("downsample1", &mut self.down1), ("downsample2", &mut self.down2)] {
            if on(name) {
                d.weights.use_bf16(cpu, 0);
            }
        }
        for (name, i) in [("inner1", &mut self.inner1), ("inner2", &mut self.inner2)] {
            if on(name) {
                i.coarse.use_bf16(cpu, 0);
                i.fine.use_bf16(cpu, 0);
            }
        }
    }

    /// Runs the dynamic layers' branches listed in `branches` as `(layer, kernel size, m)`
    /// (`conv00` .. `out3`; kernel sizes 3 to 11) through Winograd F(m, kernel) (see
    /// [`ConvWeights::use_fast`]); an error names a layer or kernel size the network lacks.
    pub fn use_fast(&mut self, branches: &[(&str, usize, usize)]) -> Result<()> {
        for &(name, ks, m) in branches {
            let layer = match name {
                "conv00" => &mut self.conv00,
                "conv01" => &mut self.conv01,
                "conv10" => &mut self.conv10,
                "conv11" => &mut self.conv11,
                "conv20" => &mut self.conv20,
                "conv21" => &mut self.conv21,
                "out1" => &mut self.out1,
                "out2" => &mut self.out2,
                "out3" => &mut self.out3,
                _ => return Err(Error::Model(format!("fast convolution: no dynamic layer {name}"))),
            };
            let branch = layer.merged.iter_mut().find(|b| b.kh == ks).ok_or_else(|| {
                Error::Model(format!("fast convolution: dynamic layer {name} has no {ks}x{ks} branch"))
            })?;
            branch.use_fast(m)?;
        }
        Ok(())
    }

    /// The first layer's convolutions of a half-resolution image `[3][h][w]` (`h`, `w`
    /// multiples of 4). They depend on the image alone: a reference view's is shared by its pairs.
    pub fn stem(&self, image: ArrayView3<f32>, isa: Isa, pool: &Pool) -> Result<Stem> {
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
        let branches = self.conv00.branches(&input, isa, pool)?;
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
        isa: Isa,
        pool: &Pool,
    ) -> Result<Features> {
        let (h, w) = (stem.h, stem.w);
        let (h1, w1, h2, w2) = (h / 2, w / 2, h / 4, w / 4);
        let e = epipole;
        let mut x = Padded::bordered_in(pool, self.conv00.cout, h, w, self.conv01.pad());
        let (y, nc, stats) =
            dyn_rows(&self.conv00, Branches::Whole(&stem.branches), h, w, e, 0, false, isa, pool)?;
        normalise(&y, &stats, h, w, Act::Leaky, &mut x, isa);
        pool.put(y);
        pool.put(nc);

        let c01 = self.dyn_block(&self.conv01, x, e, 0, 0, isa, pool)?;
        let mut x = Padded::bordered_in(pool, self.down1.weights.cout, h1, w1, self.conv10.pad());
        let y = self.down1.run(&c01, isa, pool)?;
        block_planes(&y, h1, w1, &mut x, isa);
        pool.put(y);
        let x = self.dyn_block(&self.conv10, x, e, 1, self.conv11.pad(), isa, pool)?;
        let c11 = self.dyn_block(&self.conv11, x, e, 1, 0, isa, pool)?;
        let mut x = Padded::bordered_in(pool, self.down2.weights.cout, h2, w2, self.conv20.pad());
        let y = self.down2.run(&c11, isa, pool)?;
        block_planes(&y, h2, w2, &mut x, isa);
        pool.put(y);
        let x = self.dyn_block(&self.conv20, x, e, 2, self.conv21.pad(), isa, pool)?;
        let c21 = self.dyn_block(&self.conv21, x, e, 2, self.out1.pad(), isa, pool)?;

        let (f1, nc1) = self.out_layer(&self.out1, &c21, e, 2, want_curvature, isa, pool)?;
        let mut x = Padded::bordered_in(pool, self.inner1.fine.cout, h1, w1, self.out2.pad());
        let y = self.inner1.run(&c21, &c11, isa, pool)?;
        block(&y, self.inner1.fine.cout, h1, w1, Act::Leaky, &mut x, isa);
        pool.put(y);
        c21.recycle(pool);
        c11.recycle(pool);
        let (f2, nc2) = self.out_layer(&self.out2, &x, e, 1, want_curvature, isa, pool)?;
        x.recycle(pool);
        let mut x = Padded::bordered_in(pool, self.inner2.fine.cout, h, w, self.out3.pad());
        let y = self.inner2.run(&f2, &c01, isa, pool)?;
        block(&y, self.inner2.fine.cout, h, w, Act::Leaky, &mut x, isa);
        pool.put(y);
        c01.recycle(pool);
        let (f3, nc3) = self.out_layer(&self.out3, &x, e, 0, want_curvature, isa, pool)?;
        x.recycle(pool);
        Ok(Features { features: [f1, f2, f3], curvature: [nc1, nc2, nc3] })
    }

    /// `block(dyn(x))` into a new buffer with border `pad` (`x` goes back to the pool).
    #[allow(clippy::too_many_arguments)]
    fn dyn_block(
        &self,
        layer: &DynLayer,
        x: Padded,
        epi: [f32; 3],
        level: u32,
        pad: usize,
        isa: Isa,
        pool: &Pool,
    ) -> Result<Padded> {
        let (h, w) = (x.h, x.w);
        let (y, nc, stats) = dyn_rows(layer, Branches::Of(&x), h, w, epi, level, false, isa, pool)?;
        x.recycle(pool);
        let mut out = Padded::bordered_in(pool, layer.cout, h, w, pad);
        normalise(&y, &stats, h, w, Act::Leaky, &mut out, isa);
        pool.put(y);
        pool.put(nc);
        Ok(out)
    }

    /// `tanh(instance_norm(dyn(x)))` (border 0) and `|NC|` (empty unless `want_nc`).
    #[allow(clippy::too_many_arguments)]
    fn out_layer(
        &self,
        layer: &DynLayer,
        x: &Padded,
        epi: [f32; 3],
        level: u32,
        want_nc: bool,
        isa: Isa,
        pool: &Pool,
    ) -> Result<(Padded, Array2<f32>)> {
        let (h, w) = (x.h, x.w);
        let (y, nc, stats) = dyn_rows(layer, Branches::Of(x), h, w, epi, level, want_nc, isa, pool)?;
        let mut out = Padded::bordered_in(pool, layer.cout, h, w, 0);
        normalise(&y, &stats, h, w, Act::Tanh, &mut out, isa);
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
