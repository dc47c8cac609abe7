//! Spec section 3's cost volume, never held whole: the visibility-weighted group correlation of
//! every pair is accumulated slab by slab of hypotheses, in the layout the backend reads, and
//! each slab goes straight through the first layer of the 3D U-Net. Only that layer's output
//! (8 channels) is ever whole.

use std::time::Instant;

use ndarray::ArrayView3;
use rayon::prelude::*;

use crate::engine::backend::{Backend, CostLayout, Slab, Work};
use crate::engine::buffers::AlignedVec;
use crate::engine::warp::{accumulate_cost_padded, accumulate_cost_slices, CostSource};
use crate::error::Result;
use crate::native::conv::SlabLayout;

/// `weights_i = ref_i * vis_i / (sum_j vis_j + 1e-6)`, in place of the reference features
/// `refs` (`[H * W][C]` per pair) given the visibilities `vis` (`[P][H * W]`).
pub(crate) fn weight_references(refs: &mut [AlignedVec], vis: &[f32], c: usize, ws: usize, hw: usize) {
    let npairs = refs.len();
    let mut inv = vis[..hw].to_vec();
    for i in 1..npairs {
        for (a, b) in inv.iter_mut().zip(&vis[i * hw..(i + 1) * hw]) {
            *a += *b;
        }
    }
    for a in inv.iter_mut() {
        *a = 1.0 / (*a + 1e-6);
    }
    for (i, r) in refs.iter_mut().enumerate() {
        let vi = &vis[i * hw..(i + 1) * hw];
        r.par_chunks_mut(c * ws).enumerate().for_each(|(y, row)| {
            for (x, px) in row.chunks_exact_mut(c).enumerate() {
                let p = y * ws + x;
                let k = vi[p] * inv[p];
                for v in px {
                    *v *= k;
                }
            }
        });
    }
}

/// The first layer of stage `stage`'s 3D U-Net over the cost volume of `sources` at hypotheses
/// `hyp` (`[D, H, W]`), computed slab by slab of at most `slab_bytes`: each slab, with one
/// hypothesis of context on either side, is accumulated, convolved and dropped. Returns the
/// layer's output `[8][D][H * W]` and the seconds spent in the layer itself.
pub(crate) fn conv0_over_slabs(
    backend: &dyn Backend,
    stage: usize,
    sources: &[CostSource<'_>],
    hyp: ArrayView3<'_, f32>,
    channels: usize,
    slab_bytes: usize,
    work: Work<'_>,
) -> Result<(Vec<f32>, f64)> {
    let (d, hs, ws) = hyp.dim();
    let (c, hw, pool) = (channels, hs * ws, work.pool);
    let slab = (slab_bytes / (c * hw * 4).max(1)).saturating_sub(2).clamp(1, d);
    // Every value is written by the slabs below.
    let mut skip = pool.dirty(8 * d * hw);
    let mut halo: Vec<f32> = Vec::new();
    let mut conv0_seconds = 0f64;
    for k0 in (0..d).step_by(slab) {
        let k1 = (k0 + slab).min(d);
        let n = k1 - k0 + 2;
        // Slice j of the slab holds hypothesis k0 - 1 + j (zeros outside 0..d).
        let fresh = if k0 == 0 { 0 } else { k0 + 1 };
        let end = (k1 + 1).min(d);
        let geometry = Slab { channels: c, height: hs, width: ws, d, k0, k1 };
        let last = work.lean && k1 == d;
        match backend.cost_layout() {
            CostLayout::Padded => {
                let layout = SlabLayout::new(c, n, hs, ws);
                let mut buf = pool.dirty(layout.len());
                let keep = halo.len() / layout.slice_len();
                layout.clear_unwritten(&mut buf, fresh + 1 - k0..end + 1 - k0, keep);
                buf[..halo.len()].copy_from_slice(&halo);
                accumulate_cost_padded(sources, hyp, fresh..end, &mut buf, layout, fresh + 1 - k0)?;
                halo.clear();
                halo.extend_from_slice(&buf[(n - 2) * layout.slice_len()..]);
                let t = Instant::now();
                backend.conv0(stage, &buf, geometry, &mut skip, work, last)?;
                pool.put(buf);
                conv0_seconds += t.elapsed().as_secs_f64();
            }
            CostLayout::Planar => {
                let mut buf = vec![0f32; c * n * hw];
                if k0 > 0 {
                    for (ch, h2) in halo.chunks(2 * hw).enumerate() {
                        buf[ch * n * hw..ch * n * hw + 2 * hw].copy_from_slice(h2);
                    }
                }
                accumulate_cost_slices(sources, hyp, fresh..end, &mut buf, n, fresh + 1 - k0)?;
                halo.clear();
                for ch in 0..c {
                    halo.extend_from_slice(&buf[(ch * n + n - 2) * hw..(ch * n + n) * hw]);
                }
                let t = Instant::now();
                backend.conv0(stage, &buf, geometry, &mut skip, work, last)?;
                conv0_seconds += t.elapsed().as_secs_f64();
            }
        }
    }
    // The slab buffers would sit idle through the rest of the U-Net.
    if work.lean {
        pool.clear();
    }
    Ok((skip, conv0_seconds))
}
