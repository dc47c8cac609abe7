//! The first layer of each stage's 3D U-Net (`stageN.conv0`, batch norm folded) on a slab of the
//! cost volume.

use crate::error::{Error, Result};
use crate::native::conv::{conv, ConvInput, ConvOutput, ConvWeights, SlabLayout};
use crate::native::weights::{tensor, TensorMap};
use crate::native::winograd3d::{conv3, Sink, Source};
use crate::native::Isa;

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
    isa: Isa,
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
    if let Some(fast) = weights.winograd3d() {
        let src_at =
            |ci: usize, s: usize, y: usize| (s < n && y < rows).then(|| layout.origin(s, ci) + y * c * wp);
        let out_at = |co: usize, s: usize, y: usize| (co * d + k0 + s) * hw + y * ws;
        let source = Source { data: cost, at: &src_at };
        return conv3(isa, &source, fast, (n - 2, hs, ws), Sink { data: out, at: &out_at });
    }
    for j in 0..n - 2 {
        let planes = (0..c).flat_map(|ci| (0..3).map(move |kd| layout.origin(j + kd, ci))).collect();
        let input = ConvInput::new(cost, planes, (rows, wp, c * wp), 1, -1)?;
        let planes = (0..weights.cout).map(|o| (o * d + k0 + j) * hw).collect();
        conv(isa, &input, weights, hs, ws, ConvOutput { data: out, planes, stride: ws })?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 3D Winograd form of `conv0` against its direct form on slabs of odd and even
    /// depth, with context slices and an offset `k0`.
    #[test]
    fn conv0_winograd3d_matches_direct() {
        let mut st = 3u32;
        let mut rnd = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|_| {
                    st = st.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                    (st >> 8) as f32 / (1u32 << 24) as f32 - 0.5
                })
                .collect()
        };
        let (c, cout, hs, ws, d) = (5, 8, 6, 21, 9);
        let direct =
            ConvWeights::new(&rnd(cout * c * 27), cout, c * 3, 3, Some(&rnd(cout))).unwrap().with_relu();
        let mut fast = direct.clone();
        fast.use_winograd3d(true).unwrap();
        for (n, k0) in [(3, 0), (6, 2), (11, 0)] {
            let layout = SlabLayout::new(c, n, hs, ws);
            let mut cost = vec![0f32; layout.len()];
            for j in 0..n {
                for ch in 0..c {
                    for y in 0..hs {
                        let o = layout.offset(j, ch, y);
                        cost[o..o + ws].copy_from_slice(&rnd(ws));
                    }
                }
            }
            for isa in Isa::here() {
                let mut want = vec![-1f32; cout * d * hs * ws];
                let mut got = want.clone();
                conv0_slab(&direct, &cost, layout, &mut want, d, k0, isa).unwrap();
                conv0_slab(&fast, &cost, layout, &mut got, d, k0, isa).unwrap();
                for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                    assert!((a - b).abs() < 1e-5, "{isa} n {n} k0 {k0} at {i}: {a} vs {b}");
                }
            }
        }
    }
}
