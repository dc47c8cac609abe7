//! The refinement network's residual (spec section 5, `res`) computed natively with
//! [`crate::native::conv`]; the transposed convolution splits into its output's four parity classes,
//! each a 2x2 convolution of the input.

use rayon::prelude::*;

use crate::engine::buffers::Pool;
use crate::error::{Error, Result};
use crate::native::conv::{conv, ConvOutput, ConvWeights, Padded};
use crate::native::weights::{tensor, TensorMap};
use crate::native::Isa;

/// The refinement network's weights, folded as `cdsmvs.export.kernel_weights` folds them.
#[derive(Debug, Clone)]
pub struct RefineNet {
    conv0: ConvWeights,
    conv1: ConvWeights,
    conv2: ConvWeights,
    /// Per parity class `py * 2 + px` of the transposed convolution's output.
    deconv: Vec<ConvWeights>,
    conv3: ConvWeights,
    res: ConvWeights,
}

fn conv3x3(map: &TensorMap, name: &str, cin: usize, bias: bool) -> Result<ConvWeights> {
    let (shape, w) = tensor(map, &format!("{name}.weight"))?;
    if shape.len() != 4 || shape[1] != cin || shape[2..] != [3, 3] {
        return Err(Error::Model(format!(
            "kernel_weights {name}.weight: shape {shape:?}, want [_, {cin}, 3, 3]"
        )));
    }
    if !bias {
        return ConvWeights::new(w, shape[0], cin, 3, None);
    }
    let (_, b) = tensor(map, &format!("{name}.bias"))?;
    Ok(ConvWeights::new(w, shape[0], cin, 3, Some(b))?.with_relu())
}

/// Parity `a`'s tap at offset `t` (0 or +1) of a 3-tap, stride-2 transposed convolution.
fn transposed_tap(a: usize, t: usize) -> Option<usize> {
    match (a, t) {
        (0, 0) => Some(1),
        (1, 0) => Some(2),
        (1, 1) => Some(0),
        _ => None,
    }
}

impl RefineNet {
    pub fn load(map: &TensorMap) -> Result<Self> {
        let (shape, w) = tensor(map, "refine.deconv.weight")?;
        let (_, b) = tensor(map, "refine.deconv.bias")?;
        if shape.len() != 4 || shape[2..] != [3, 3] || b.len() != shape[1] {
            return Err(Error::Model(format!("kernel_weights refine.deconv.weight: shape {shape:?}")));
        }
        let (cin, cout) = (shape[0], shape[1]);
        let mut deconv = Vec::with_capacity(4);
        for class in 0..4 {
            let (py, px) = (class / 2, class % 2);
            let mut packed = vec![0f32; cout * cin * 4];
            for o in 0..cout {
                for ci in 0..cin {
                    for ty in 0..2 {
                        for tx in 0..2 {
                            if let (Some(ky), Some(kx)) = (transposed_tap(py, ty), transposed_tap(px, tx)) {
                                packed[((o * cin + ci) * 2 + ty) * 2 + tx] =
                                    w[((ci * cout + o) * 3 + ky) * 3 + kx];
                            }
                        }
                    }
                }
            }
            deconv.push(ConvWeights::new(&packed, cout, cin, 2, Some(b))?.with_relu());
        }
        let net = Self {
            conv0: conv3x3(map, "refine.conv0", 3, true)?,
            conv1: conv3x3(map, "refine.conv1", 1, true)?,
            conv2: conv3x3(map, "refine.conv2", 8, true)?,
            deconv,
            conv3: conv3x3(map, "refine.conv3", 16, true)?,
            res: conv3x3(map, "refine.res", 8, false)?,
        };
        if net.conv2.cin != net.conv1.cout || cin != net.conv2.cout || net.conv3.cin != cout + net.conv0.cout
        {
            return Err(Error::Model("kernel_weights: the refinement's layers do not chain".into()));
        }
        Ok(net)
    }

    /// `res [h][w]` of an image band `[3][h][w]` and its stage-3 depth `[h/2][w/2]` with
    /// `[depth_min, depth_max, interval]` (what `refine_res` computes).
    pub fn residual(
        &self,
        image: &[f32],
        depth: &[f32],
        (h, w): (usize, usize),
        dr: [f32; 3],
        isa: Isa,
        pool: &Pool,
    ) -> Result<Vec<f32>> {
        let (h2, w2) = (h / 2, w / 2);
        if h % 2 != 0 || w % 2 != 0 || image.len() != 3 * h * w || depth.len() != h2 * w2 {
            return Err(Error::Shape(format!(
                "refinement of a {h}x{w} band from {} image and {} depth values",
                image.len(),
                depth.len()
            )));
        }
        let [dmin, dmax, iv] = dr;
        let (lo, hi) = (dmin / iv, dmax / iv);
        let mut n = Padded::bordered_in(pool, 1, h2, w2, 1);
        n.rows_mut().for_each(|(_, y, row)| {
            for (v, d) in row.iter_mut().zip(&depth[y * w2..(y + 1) * w2]) {
                *v = (d / iv - lo) / (hi - lo) * 10.0;
            }
        });
        let c1 = self.layer(&n, &self.conv1, 1, isa, pool)?;
        n.recycle(pool);
        let c2 = self.layer(&c1, &self.conv2, 1, isa, pool)?;
        c1.recycle(pool);
        // cat(b, a): planes 0..8 the upsampled branch, 8..16 the image's.
        let cb = self.conv3.cin - self.conv0.cout;
        let mut cat = Padded::bordered_in(pool, self.conv3.cin, h, w, 1);
        let mut img = Padded::bordered_in(pool, 3, h, w, 1);
        img.rows_mut()
            .for_each(|(i, y, row)| row.copy_from_slice(&image[(i * h + y) * w..(i * h + y + 1) * w]));
        let planes = (cb..self.conv3.cin).map(|o| cat.plane_offset(o) + cat.stride + 1).collect();
        let stride = cat.stride;
        conv(isa, &img.input(-1)?, &self.conv0, h, w, ConvOutput { data: &mut cat.data, planes, stride })?;
        img.recycle(pool);
        let plane = h2 * w2;
        let mut tmp = pool.dirty(4 * cb * plane);
        for (class, wts) in self.deconv.iter().enumerate() {
            let planes = (0..cb).map(|o| (class * cb + o) * plane).collect();
            conv(isa, &c2.input(0)?, wts, h2, w2, ConvOutput { data: &mut tmp, planes, stride: w2 })?;
        }
        c2.recycle(pool);
        cat.rows_mut().filter(|(o, _, _)| *o < cb).for_each(|(o, y, row)| {
            let base = ((y % 2) * 2 * cb + o) * plane + (y / 2) * w2;
            let (even, odd) = (&tmp[base..base + w2], &tmp[base + cb * plane..base + cb * plane + w2]);
            for m in 0..w2 {
                row[2 * m] = even[m];
                row[2 * m + 1] = odd[m];
            }
        });
        pool.put(tmp);
        let c3 = self.layer(&cat, &self.conv3, 1, isa, pool)?;
        cat.recycle(pool);
        let mut out = vec![0f32; h * w];
        conv(
            isa,
            &c3.input(-1)?,
            &self.res,
            h,
            w,
            ConvOutput { data: &mut out, planes: vec![0], stride: w },
        )?;
        c3.recycle(pool);
        Ok(out)
    }

    /// A 3x3 "same" convolution of `x` into a new buffer with border `pad`.
    fn layer(&self, x: &Padded, wts: &ConvWeights, pad: usize, isa: Isa, pool: &Pool) -> Result<Padded> {
        let (h, w) = (x.h, x.w);
        let mut out = Padded::bordered_in(pool, wts.cout, h, w, pad);
        let planes = (0..wts.cout).map(|o| out.plane_offset(o) + pad * out.stride + pad).collect();
        let stride = out.stride;
        conv(isa, &x.input(-1)?, wts, h, w, ConvOutput { data: &mut out.data, planes, stride })?;
        Ok(out)
    }
}
