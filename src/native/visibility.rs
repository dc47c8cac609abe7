//! The visibility networks `Vis_s` (spec section 4) computed natively with [`crate::native::conv`]:
//! three 3x3 ConvBnReLU layers and a 1x1 convolution, then the sigmoid.

use rayon::prelude::*;

use crate::engine::buffers::Pool;
use crate::error::{Error, Result};
use crate::native::conv::{conv, ConvOutput, ConvWeights, Padded};
use crate::native::simd::exp;
use crate::native::weights::{tensor, TensorMap};
use crate::native::Isa;

/// One stage's visibility network.
#[derive(Debug, Clone)]
pub struct VisNet {
    layers: Vec<ConvWeights>,
    last: ConvWeights,
}

impl VisNet {
    /// From the `stage{stage}.vis*` tensors of `kernel_weights`.
    pub fn load(map: &TensorMap, stage: usize) -> Result<Self> {
        let layer = |k: usize, cin: usize, ks: usize| -> Result<ConvWeights> {
            let (shape, w) = tensor(map, &format!("stage{stage}.vis{k}.weight"))?;
            let (_, b) = tensor(map, &format!("stage{stage}.vis{k}.bias"))?;
            if shape.len() != 4 || shape[1] != cin || shape[2] != ks || shape[3] != ks {
                return Err(Error::Model(format!(
                    "kernel_weights stage{stage}.vis{k}.weight: shape {shape:?}, want [_, {cin}, {ks}, {ks}]"
                )));
            }
            ConvWeights::new(w, shape[0], cin, ks, Some(b))
        };
        let mut layers: Vec<ConvWeights> = Vec::with_capacity(3);
        for k in 0..3 {
            let cin = layers.last().map_or(2, |l| l.cout);
            layers.push(layer(k, cin, 3)?.with_relu());
        }
        let last = layer(3, layers[2].cout, 1)?;
        if last.cout != 1 {
            return Err(Error::Model(format!("stage{stage}.vis3 has {} outputs, not 1", last.cout)));
        }
        Ok(Self { layers, last })
    }

    /// The visibility `[h][w]` of one pair from its entropy and the reference's `|NC|`.
    pub fn run(
        &self,
        entropy: &[f32],
        curvature: &[f32],
        h: usize,
        w: usize,
        isa: Isa,
        pool: &Pool,
    ) -> Result<Vec<f32>> {
        if entropy.len() != h * w || curvature.len() != h * w {
            return Err(Error::Shape(format!(
                "visibility of a {h}x{w} map from {} entropies and {} curvatures",
                entropy.len(),
                curvature.len()
            )));
        }
        let mut x = Padded::bordered_in(pool, 2, h, w, 1);
        x.rows_mut().for_each(|(i, y, row)| {
            let src = if i == 0 { entropy } else { curvature };
            row.copy_from_slice(&src[y * w..(y + 1) * w]);
        });
        for (k, layer) in self.layers.iter().enumerate() {
            // The last 3x3 layer feeds a 1x1 convolution, which needs no border.
            let pad = if k + 1 < self.layers.len() { 1 } else { 0 };
            let mut next = Padded::bordered_in(pool, layer.cout, h, w, pad);
            let planes = (0..layer.cout).map(|o| next.plane_offset(o) + pad * next.stride + pad).collect();
            let stride = next.stride;
            conv(isa, &x.input(-1)?, layer, h, w, ConvOutput { data: &mut next.data, planes, stride })?;
            x.recycle(pool);
            x = next;
        }
        let mut out = vec![0f32; h * w];
        conv(isa, &x.input(0)?, &self.last, h, w, ConvOutput { data: &mut out, planes: vec![0], stride: w })?;
        x.recycle(pool);
        for v in out.iter_mut() {
            *v = 1.0 / (1.0 + exp(-*v));
        }
        Ok(out)
    }
}
