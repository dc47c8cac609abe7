//! The first layer of each stage's 3D U-Net (`stageN.conv0`, batch norm folded) on a slab of the
//! cost volume.

use crate::error::{Error, Result};
use crate::native::conv::{conv, ConvInput, ConvOutput, ConvWeights, SlabLayout};
use crate::native::weights::{tensor, TensorMap};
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
    for j in 0..n - 2 {
        let planes = (0..c).flat_map(|ci| (0..3).map(move |kd| layout.origin(j + kd, ci))).collect();
        let input = ConvInput::new(cost, planes, (rows, wp, c * wp), 1, -1)?;
        let planes = (0..weights.cout).map(|o| (o * d + k0 + j) * hw).collect();
        conv(isa, &input, weights, hs, ws, ConvOutput { data: out, planes, stride: ws })?;
    }
    Ok(())
}
