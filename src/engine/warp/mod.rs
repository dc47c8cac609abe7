//! Homography warping of source features onto the reference view for every depth hypothesis
//! (spec section 4, "Warp").

use nalgebra::Matrix4;
use ndarray::{Array4, ArrayView3};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::geometry::camera::Camera;

#[cfg(target_arch = "x86_64")]
mod avx2;
mod cost;
mod entropy;
mod pixels;
#[cfg(test)]
mod tests;

pub use cost::{accumulate_cost, accumulate_cost_padded, accumulate_cost_slices, CostSource};
pub use entropy::pair_entropy;
pub use pixels::{pixel_major, pixel_major_rows, pixel_major_rows_in, PaddedPixels};

use cost::CostJob;
use entropy::EntropyJob;

/// Intrinsics scale of stage `stage` (1, 2, 3 -> 1/8, 1/4, 1/2 of the network-size K).
pub fn stage_scale(stage: usize) -> Result<f64> {
    match stage {
        1 => Ok(0.125),
        2 => Ok(0.25),
        3 => Ok(0.5),
        _ => Err(Error::InvalidOption {
            name: "stage",
            value: stage.to_string(),
            msg: "stages are 1, 2 and 3".into(),
        }),
    }
}

/// 4x4 projection of a network-size camera at stage `stage`: `[[K_s, 0], [0, 1]] @ E`.
pub fn stage_projection(camera: &Camera, stage: usize) -> Result<Matrix4<f64>> {
    let f = stage_scale(stage)?;
    Ok(camera.scaled(f, f).projection())
}

/// `M = P_src @ inverse(P_ref)` split into its rotation-like 3x3 part and translation, in f32.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WarpMatrix {
    /// `M[:3, :3]`, applied to `(x, y, 1)` and scaled by the depth.
    pub rot: [[f32; 3]; 3],
    /// `M[:3, 3]`.
    pub trans: [f32; 3],
}

impl WarpMatrix {
    /// From the two 4x4 projections (computed in f64, stored in f32).
    pub fn new(ref_proj: &Matrix4<f64>, src_proj: &Matrix4<f64>) -> Result<Self> {
        let inv = ref_proj.try_inverse().ok_or_else(|| {
            Error::Scene("the reference projection is singular; check its camera (K and extrinsic)".into())
        })?;
        Ok(Self::from_matrix(&(src_proj * inv)))
    }

    /// From `M = P_src @ inverse(P_ref)` already computed (rows 0..3 are used).
    pub fn from_matrix(m: &Matrix4<f64>) -> Self {
        let mut rot = [[0f32; 3]; 3];
        let mut trans = [0f32; 3];
        for r in 0..3 {
            for c in 0..3 {
                rot[r][c] = m[(r, c)] as f32;
            }
            trans[r] = m[(r, 3)] as f32;
        }
        WarpMatrix { rot, trans }
    }

    /// From network-size cameras at stage `stage`.
    pub fn for_stage(ref_cam: &Camera, src_cam: &Camera, stage: usize) -> Result<Self> {
        Self::new(&stage_projection(ref_cam, stage)?, &stage_projection(src_cam, stage)?)
    }

    /// Source pixel coordinates of reference pixel `(x, y)` at depth `d`.
    #[inline]
    pub fn project(&self, x: f32, y: f32, d: f32) -> (f32, f32) {
        let m = &self.rot;
        let r0 = m[0][0] * x + m[0][1] * y + m[0][2];
        let r1 = m[1][0] * x + m[1][1] * y + m[1][2];
        let r2 = m[2][0] * x + m[2][1] * y + m[2][2];
        let p0 = r0 * d + self.trans[0];
        let p1 = r1 * d + self.trans[1];
        let p2 = r2 * d + self.trans[2] + 1e-6;
        (p0 / p2, p1 / p2)
    }
}

/// Bilinear taps into a source plane padded by one zero pixel on every side: `base` is the padded
/// index of the top-left corner, `wt` the grid_sample weights (nw, ne, sw, se). Corners outside the
/// image land in the zero border, so they contribute 0 without a branch per channel.
#[derive(Clone, Copy, Default)]
pub(super) struct Taps {
    pub(super) base: u32,
    pub(super) wt: [f32; 4],
}

#[inline]
pub(super) fn taps(px: f32, py: f32, w: usize, h: usize) -> Taps {
    // Also rejects NaN and values too large for integer conversion.
    if !(px > -1.0 && py > -1.0 && px < w as f32 && py < h as f32) {
        return Taps::default();
    }
    let x0 = px.floor();
    let y0 = py.floor();
    let (x1, y1) = (x0 + 1.0, y0 + 1.0);
    // x0, y0 >= -1, so +1 is a valid padded index.
    let base = ((y0 as i64 + 1) as usize * (w + 2) + (x0 as i64 + 1) as usize) as u32;
    Taps {
        base,
        wt: [(x1 - px) * (y1 - py), (px - x0) * (y1 - py), (x1 - px) * (py - y0), (px - x0) * (py - y0)],
    }
}

/// Warps `src` `[C, Hs, Ws]` to the reference grid for every hypothesis of `hyp` `[D, H, W]`,
/// writing `[C, D, H, W]` (row-major) into `out`, which must hold `C * D * H * W` values. Sampling
/// is bilinear in pixel coordinates with zeros outside the source (grid_sample, align_corners=True,
/// padding zeros). Parallel over hypotheses and blocks of rows.
pub fn warp_into(src: ArrayView3<f32>, hyp: ArrayView3<f32>, m: &WarpMatrix, out: &mut [f32]) -> Result<()> {
    let (c, hs, ws) = src.dim();
    let (d, h, w) = hyp.dim();
    let need = c * d * h * w;
    if out.len() != need {
        return Err(Error::Shape(format!(
            "warp output holds {} values; [C={c}, D={d}, H={h}, W={w}] needs {need}",
            out.len()
        )));
    }
    if need == 0 {
        return Ok(());
    }
    let (hp, wp) = (hs + 2, ws + 2);
    if hp * wp > u32::MAX as usize {
        return Err(Error::Shape(format!("source feature map {hs}x{ws} is too large")));
    }
    let hyp = hyp.as_standard_layout();
    let Some(hyp) = hyp.as_slice() else {
        return Err(Error::Shape("warp hypotheses are not contiguous".into()));
    };
    // Zero-bordered copy of the source: C * (Hs+2) * (Ws+2), small next to the output.
    let plane_len = hp * wp;
    let mut padded = vec![0f32; c * plane_len];
    for (ch, plane) in padded.chunks_mut(plane_len).enumerate() {
        for (y, row) in src.index_axis(ndarray::Axis(0), ch).outer_iter().enumerate() {
            let dst = &mut plane[(y + 1) * wp + 1..(y + 1) * wp + 1 + ws];
            for (o, v) in dst.iter_mut().zip(row.iter()) {
                *o = *v;
            }
        }
    }

    // Blocks of about 1024 pixels keep the tap table in L1/L2 while it is reused for every channel.
    let rows = (1024 / w).clamp(1, h);
    let blocks = h.div_ceil(rows);
    let mut tasks: Vec<Vec<&mut [f32]>> = (0..d * blocks).map(|_| Vec::with_capacity(c)).collect();
    for chan in out.chunks_mut(d * h * w) {
        for (k, plane) in chan.chunks_mut(h * w).enumerate() {
            for (b, blk) in plane.chunks_mut(rows * w).enumerate() {
                tasks[k * blocks + b].push(blk);
            }
        }
    }
    tasks.into_par_iter().enumerate().for_each(|(t, mut outs)| {
        let (k, b) = (t / blocks, t % blocks);
        let y_start = b * rows;
        let n = outs.first().map_or(0, |o| o.len());
        let depth = &hyp[k * h * w + y_start * w..k * h * w + y_start * w + n];
        let table: Vec<Taps> = (0..n)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (y_start + i / w) as f32);
                let (px, py) = m.project(x, y, depth[i]);
                taps(px, py, ws, hs)
            })
            .collect();
        for (ch, o) in outs.iter_mut().enumerate() {
            let s = &padded[ch * plane_len..(ch + 1) * plane_len];
            for (v, tp) in o.iter_mut().zip(&table) {
                let b = tp.base as usize;
                let (r0, r1) = (&s[b..b + 2], &s[b + wp..b + wp + 2]);
                *v = tp.wt[0] * r0[0] + tp.wt[1] * r0[1] + tp.wt[2] * r1[0] + tp.wt[3] * r1[1];
            }
        }
    });
    Ok(())
}

/// [`warp_into`] with `M = P_src @ inverse(P_ref)` given as a 4x4 f64 matrix (converted to f32).
pub fn warp_source(
    src: ArrayView3<f32>,
    m: &Matrix4<f64>,
    hyp: ArrayView3<f32>,
    out: &mut [f32],
) -> Result<()> {
    warp_into(src, hyp, &WarpMatrix::from_matrix(m), out)
}

/// [`warp_into`] into a new `[C, D, H, W]` array.
pub fn warp(src: ArrayView3<f32>, hyp: ArrayView3<f32>, m: &WarpMatrix) -> Result<Array4<f32>> {
    let (c, _, _) = src.dim();
    let (d, h, w) = hyp.dim();
    let mut out = vec![0f32; c * d * h * w];
    warp_into(src, hyp, m, &mut out)?;
    Array4::from_shape_vec((c, d, h, w), out).map_err(|e| Error::Shape(e.to_string()))
}

// ------------------------------------------------------------------------------------------------
// Fused kernels of the engine: the similarity entropy of each pair and the visibility-weighted
// cost volume, computed while warping. Features are kept pixel-major (`[pixel][C]`) so the four
// bilinear taps of a sample each read C contiguous values and the channel loops vectorise.
// ------------------------------------------------------------------------------------------------

/// The bilinear sample of a pixel-major padded map at `t`: `nw, ne, sw, se` weighted in
/// grid_sample's order.
#[inline(always)]
pub(super) fn sample<const C: usize>(src: &[f32], row: usize, t: &Taps) -> [f32; C] {
    let b = t.base as usize * C;
    let top = &src[b..b + 2 * C];
    let bot = &src[b + row..b + row + 2 * C];
    let mut v = [0f32; C];
    for c in 0..C {
        v[c] = t.wt[0] * top[c] + t.wt[1] * top[C + c] + t.wt[2] * bot[c] + t.wt[3] * bot[C + c];
    }
    v
}

/// `sum_c a[c] * b[c]` in eight lanes (vectorises; the order differs from a sequential sum only
/// by rounding).
#[inline(always)]
pub(super) fn dot<const C: usize>(a: &[f32], b: &[f32; C]) -> f32 {
    let a = &a[..C];
    if !C.is_multiple_of(8) {
        return a.iter().zip(b).map(|(x, y)| x * y).sum();
    }
    let mut lanes = [0f32; 8];
    for c in (0..C).step_by(8) {
        for l in 0..8 {
            lanes[l] += a[c + l] * b[c + l];
        }
    }
    ((lanes[0] + lanes[4]) + (lanes[1] + lanes[5])) + ((lanes[2] + lanes[6]) + (lanes[3] + lanes[7]))
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Isa {
    Scalar,
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    Avx2,
}

impl Isa {
    fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            return Isa::Avx2;
        }
        Isa::Scalar
    }
}

pub(super) fn check_hyp<'a>(hyp: &'a ArrayView3<'a, f32>, h: usize, w: usize) -> Result<&'a [f32]> {
    let (_, hh, ww) = hyp.dim();
    if (hh, ww) != (h, w) {
        return Err(Error::Shape(format!("hypotheses are {hh}x{ww}, the reference map is {h}x{w}")));
    }
    hyp.as_slice().ok_or_else(|| Error::Shape("warp hypotheses are not contiguous".into()))
}
