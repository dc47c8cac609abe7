//! Homography warping of source features onto the reference view for every depth hypothesis
//! (spec section 4, "Warp").

use nalgebra::Matrix4;
use ndarray::{Array4, ArrayView3};
use rayon::prelude::*;

use crate::engine::buffers::{AlignedVec, Pool};
use crate::error::{Error, Result};
use crate::geometry::camera::Camera;
use crate::native::conv::SlabLayout;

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
struct Taps {
    base: u32,
    wt: [f32; 4],
}

#[inline]
fn taps(px: f32, py: f32, w: usize, h: usize) -> Taps {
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

/// Feature maps of one image in pixel-major order with a one-pixel zero border:
/// `[(H + 2) * (W + 2)][C]`, ready for [`pair_entropy`] and [`accumulate_cost`].
#[derive(Debug, Clone)]
pub struct PaddedPixels {
    channels: usize,
    height: usize,
    width: usize,
    data: AlignedVec,
}

impl PaddedPixels {
    /// From `[C, H, W]` (any strides).
    pub fn from_chw(src: ArrayView3<f32>) -> Self {
        let (c, h, w) = src.dim();
        let wp = w + 2;
        let mut data = AlignedVec::zeros((h + 2) * wp * c);
        data.par_chunks_mut(wp * c).enumerate().for_each(|(yp, row)| {
            if yp == 0 || yp > h {
                return;
            }
            let y = yp - 1;
            for ch in 0..c {
                let plane = src.index_axis(ndarray::Axis(0), ch);
                let line = plane.row(y);
                for (x, v) in line.iter().enumerate() {
                    row[(x + 1) * c + ch] = *v;
                }
            }
        });
        Self { channels: c, height: h, width: w, data }
    }

    /// From `c` maps of `h x w` given by rows: `row(channel, y)` (`w` values).
    pub fn from_rows<'a>(
        c: usize,
        h: usize,
        w: usize,
        row: impl Fn(usize, usize) -> &'a [f32] + Sync,
    ) -> Self {
        Self::fill_rows(AlignedVec::zeros((h + 2) * (w + 2) * c), c, h, w, row)
    }

    /// [`PaddedPixels::from_rows`] into a buffer from `pool` (give it back with
    /// [`PaddedPixels::recycle`]).
    pub fn from_rows_in<'a>(
        pool: &Pool,
        c: usize,
        h: usize,
        w: usize,
        row: impl Fn(usize, usize) -> &'a [f32] + Sync,
    ) -> Self {
        Self::fill_rows(AlignedVec::from_pool(pool, (h + 2) * (w + 2) * c, true), c, h, w, row)
    }

    /// The interior rows of zeroed `data` from `row(channel, y)`.
    fn fill_rows<'a>(
        mut data: AlignedVec,
        c: usize,
        h: usize,
        w: usize,
        row: impl Fn(usize, usize) -> &'a [f32] + Sync,
    ) -> Self {
        let wp = w + 2;
        data.par_chunks_mut(wp * c).enumerate().for_each(|(yp, line)| {
            if yp == 0 || yp > h {
                return;
            }
            interleave(c, w, |ch| row(ch, yp - 1), &mut line[c..(w + 1) * c]);
        });
        Self { channels: c, height: h, width: w, data }
    }

    /// `(C, H, W)` of the unpadded map.
    pub fn dim(&self) -> (usize, usize, usize) {
        (self.channels, self.height, self.width)
    }

    /// Return the buffer to `pool`.
    pub fn recycle(self, pool: &Pool) {
        self.data.recycle(pool);
    }
}

/// `[H * W][C]` pixel-major copy of `c` maps of `h x w` given by rows: `row(channel, y)`.
pub fn pixel_major_rows<'a>(
    c: usize,
    h: usize,
    w: usize,
    row: impl Fn(usize, usize) -> &'a [f32] + Sync,
) -> AlignedVec {
    fill_pixel_major(AlignedVec::zeros(h * w * c), c, w, row)
}

/// [`pixel_major_rows`] into a buffer from `pool`.
pub fn pixel_major_rows_in<'a>(
    pool: &Pool,
    c: usize,
    h: usize,
    w: usize,
    row: impl Fn(usize, usize) -> &'a [f32] + Sync,
) -> AlignedVec {
    fill_pixel_major(AlignedVec::from_pool(pool, h * w * c, false), c, w, row)
}

/// Every row of `out` (`[h * w][c]`) from `row(channel, y)`.
fn fill_pixel_major<'a>(
    mut out: AlignedVec,
    c: usize,
    w: usize,
    row: impl Fn(usize, usize) -> &'a [f32] + Sync,
) -> AlignedVec {
    if c * w > 0 {
        out.par_chunks_mut(w * c).enumerate().for_each(|(y, line)| interleave(c, w, |ch| row(ch, y), line));
    }
    out
}

/// `out[x * c + ch] = row(ch)[x]` for one row of `w` pixels.
fn interleave<'a>(c: usize, w: usize, row: impl Fn(usize) -> &'a [f32], out: &mut [f32]) {
    for ch in 0..c {
        let r = &row(ch)[..w];
        for (x, v) in r.iter().enumerate() {
            out[x * c + ch] = *v;
        }
    }
}

/// `[H * W][C]` pixel-major copy of a `[C, H, W]` map (any strides).
pub fn pixel_major(src: ArrayView3<f32>) -> AlignedVec {
    let (c, h, w) = src.dim();
    let mut out = AlignedVec::zeros(h * w * c);
    out.par_chunks_mut(w * c).enumerate().for_each(|(y, row)| {
        for ch in 0..c {
            for (x, v) in src.index_axis(ndarray::Axis(0), ch).row(y).iter().enumerate() {
                row[x * c + ch] = *v;
            }
        }
    });
    out
}

/// The bilinear sample of a pixel-major padded map at `t`: `nw, ne, sw, se` weighted in
/// grid_sample's order.
#[inline(always)]
fn sample<const C: usize>(src: &[f32], row: usize, t: &Taps) -> [f32; C] {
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
fn dot<const C: usize>(a: &[f32], b: &[f32; C]) -> f32 {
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

/// Entropy `-sum_D p log p` of `softmax_D(sims)` with `log p` the log-softmax (as torch forms it);
/// `sims` is overwritten.
#[inline(always)]
fn entropy_of(sims: &mut [f32]) -> f32 {
    let m = sims.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut z = 0f32;
    for s in sims.iter_mut() {
        *s -= m;
        z += s.exp();
    }
    let lz = z.ln();
    let inv = 1.0 / z;
    let mut e = 0f32;
    for s in sims.iter() {
        let lp = s - lz;
        e -= (s.exp() * inv) * lp;
    }
    e
}

struct EntropyJob<'a> {
    src: &'a [f32],
    refp: &'a [f32],
    m: &'a WarpMatrix,
    hyp: &'a [f32],
    d: usize,
    h: usize,
    w: usize,
    hs: usize,
    ws: usize,
}

#[inline(always)]
fn entropy_rows_impl<const C: usize>(job: &EntropyJob<'_>, y0: usize, out: &mut [f32], sims: &mut Vec<f32>) {
    let (d, h, w) = (job.d, job.h, job.w);
    let row = (job.ws + 2) * C;
    let m = &job.m.rot;
    let tr = &job.m.trans;
    sims.resize(d, 0.0);
    for (i, o) in out.iter_mut().enumerate() {
        let (x, y) = ((i % w) as f32, (y0 + i / w) as f32);
        let p = y0 * w + i;
        let r0 = m[0][0] * x + m[0][1] * y + m[0][2];
        let r1 = m[1][0] * x + m[1][1] * y + m[1][2];
        let r2 = m[2][0] * x + m[2][1] * y + m[2][2];
        let rf = &job.refp[p * C..p * C + C];
        for (k, s) in sims.iter_mut().enumerate() {
            let dep = job.hyp[k * h * w + p];
            let z = r2 * dep + tr[2] + 1e-6;
            let t = taps((r0 * dep + tr[0]) / z, (r1 * dep + tr[1]) / z, job.ws, job.hs);
            *s = dot::<C>(rf, &sample::<C>(job.src, row, &t));
        }
        *o = entropy_of(sims);
    }
}

fn entropy_rows_dyn(job: &EntropyJob<'_>, c: usize, y0: usize, out: &mut [f32], sims: &mut Vec<f32>) {
    let (d, h, w) = (job.d, job.h, job.w);
    let row = (job.ws + 2) * c;
    sims.resize(d, 0.0);
    for (i, o) in out.iter_mut().enumerate() {
        let (x, y) = ((i % w) as f32, (y0 + i / w) as f32);
        let p = y0 * w + i;
        let rf = &job.refp[p * c..p * c + c];
        for (k, s) in sims.iter_mut().enumerate() {
            let (px, py) = job.m.project(x, y, job.hyp[k * h * w + p]);
            let t = taps(px, py, job.ws, job.hs);
            let b = t.base as usize * c;
            let mut acc = 0f32;
            for (ch, r) in rf.iter().enumerate() {
                let v = t.wt[0] * job.src[b + ch]
                    + t.wt[1] * job.src[b + c + ch]
                    + t.wt[2] * job.src[b + row + ch]
                    + t.wt[3] * job.src[b + row + c + ch];
                acc += r * v;
            }
            *s = acc;
        }
        *o = entropy_of(sims);
    }
}

/// AVX2 + FMA versions of the fused kernels. The coordinates and taps of eight samples (eight
/// reference pixels at one hypothesis) are formed at once in vector lanes; each sample's four
/// taps are then `C / 8` vectors each.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{CostJob, EntropyJob, WarpMatrix};

    /// The taps of eight samples, lane `j` of each array, as [`super::taps`] forms them.
    #[derive(Default)]
    #[repr(C, align(32))]
    pub(super) struct Taps8 {
        pub base: [u32; 8],
        pub wt: [[f32; 8]; 4],
        /// Bit `j` is set where sample `j` has a corner inside the image.
        pub valid: u32,
    }

    /// The bounds the taps of one source map need, as vectors.
    #[derive(Clone, Copy)]
    pub(super) struct Bounds {
        w: __m256,
        h: __m256,
        row: __m256i,
    }

    impl Bounds {
        #[inline(always)]
        pub(super) unsafe fn new(ws: usize, hs: usize) -> Self {
            // Products and sums wrap like u32, so padded indices below 2^32 come out exact.
            Bounds {
                w: _mm256_set1_ps(ws as f32),
                h: _mm256_set1_ps(hs as f32),
                row: _mm256_set1_epi32((ws + 2) as i32),
            }
        }
    }

    /// `M[:3, :3] @ (x, y, 1)` for eight pixels, in the scalar code's order of operations.
    #[inline(always)]
    pub(super) unsafe fn rays(m: &WarpMatrix, x: __m256, y: __m256) -> [__m256; 3] {
        let r = &m.rot;
        let mut out = [_mm256_setzero_ps(); 3];
        for (o, r) in out.iter_mut().zip(r) {
            let a =
                _mm256_add_ps(_mm256_mul_ps(_mm256_set1_ps(r[0]), x), _mm256_mul_ps(_mm256_set1_ps(r[1]), y));
            *o = _mm256_add_ps(a, _mm256_set1_ps(r[2]));
        }
        out
    }

    /// The taps of the rays `r` at depths `dep` (eight lanes), as [`super::taps`] of
    /// [`WarpMatrix::project`]: the same operations, so the same values.
    #[inline(always)]
    pub(super) unsafe fn taps8(m: &WarpMatrix, r: &[__m256; 3], dep: __m256, b: &Bounds, t: &mut Taps8) {
        let tr = &m.trans;
        let z = _mm256_add_ps(
            _mm256_add_ps(_mm256_mul_ps(r[2], dep), _mm256_set1_ps(tr[2])),
            _mm256_set1_ps(1e-6),
        );
        let px = _mm256_div_ps(_mm256_add_ps(_mm256_mul_ps(r[0], dep), _mm256_set1_ps(tr[0])), z);
        let py = _mm256_div_ps(_mm256_add_ps(_mm256_mul_ps(r[1], dep), _mm256_set1_ps(tr[1])), z);
        let m1 = _mm256_set1_ps(-1.0);
        // Ordered comparisons: NaN lanes are outside.
        let valid = _mm256_and_ps(
            _mm256_and_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(px, m1), _mm256_cmp_ps::<_CMP_GT_OQ>(py, m1)),
            _mm256_and_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(px, b.w), _mm256_cmp_ps::<_CMP_LT_OQ>(py, b.h)),
        );
        let (x0, y0) = (_mm256_floor_ps(px), _mm256_floor_ps(py));
        let one = _mm256_set1_ps(1.0);
        let (x1, y1) = (_mm256_add_ps(x0, one), _mm256_add_ps(y0, one));
        let (ax, bx) = (_mm256_sub_ps(x1, px), _mm256_sub_ps(px, x0));
        let (ay, by) = (_mm256_sub_ps(y1, py), _mm256_sub_ps(py, y0));
        let wt = [_mm256_mul_ps(ax, ay), _mm256_mul_ps(bx, ay), _mm256_mul_ps(ax, by), _mm256_mul_ps(bx, by)];
        for (o, v) in t.wt.iter_mut().zip(wt) {
            _mm256_store_ps(o.as_mut_ptr(), _mm256_and_ps(v, valid));
        }
        // x1, y1 are the padded column and row of the top-left corner (exact small integers
        // in valid lanes; the others are masked to 0).
        let base =
            _mm256_add_epi32(_mm256_mullo_epi32(_mm256_cvttps_epi32(y1), b.row), _mm256_cvttps_epi32(x1));
        _mm256_store_si256(t.base.as_mut_ptr().cast(), _mm256_and_si256(base, _mm256_castps_si256(valid)));
        t.valid = _mm256_movemask_ps(valid) as u32;
    }

    /// Pixel coordinates of reference pixels `x, y ..` (row-major, `w` per row) in eight lanes,
    /// advancing `(x, y)` by eight; lanes past the end repeat earlier pixels.
    #[inline(always)]
    pub(super) unsafe fn pixels8(x: &mut usize, y: &mut usize, w: usize) -> (__m256, __m256) {
        if *x + 8 <= w {
            let xv = _mm256_add_ps(
                _mm256_set1_ps(*x as f32),
                _mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0),
            );
            let yv = _mm256_set1_ps(*y as f32);
            *x += 8;
            if *x == w {
                *x = 0;
                *y += 1;
            }
            return (xv, yv);
        }
        let (mut xs, mut ys) = ([0f32; 8], [0f32; 8]);
        for (xo, yo) in xs.iter_mut().zip(ys.iter_mut()) {
            (*xo, *yo) = (*x as f32, *y as f32);
            *x += 1;
            if *x == w {
                *x = 0;
                *y += 1;
            }
        }
        (_mm256_loadu_ps(xs.as_ptr()), _mm256_loadu_ps(ys.as_ptr()))
    }

    /// Eight depths from `d` (`n` of them valid; the other lanes get 1).
    #[inline(always)]
    pub(super) unsafe fn depths8(d: *const f32, n: usize) -> __m256 {
        if n == 8 {
            return _mm256_loadu_ps(d);
        }
        let mut v = [1f32; 8];
        std::ptr::copy_nonoverlapping(d, v.as_mut_ptr(), n);
        _mm256_loadu_ps(v.as_ptr())
    }

    /// The bilinear sample of lanes `l..l + 8` at `b` (`row` floats per padded row, `c` per
    /// pixel): `nw, ne, sw, se` in grid_sample's order.
    #[inline(always)]
    pub(super) unsafe fn bilerp(b: *const f32, c: usize, row: usize, l: usize, w: &[__m256; 4]) -> __m256 {
        let v = _mm256_mul_ps(w[0], _mm256_loadu_ps(b.add(l)));
        let v = _mm256_fmadd_ps(w[1], _mm256_loadu_ps(b.add(c + l)), v);
        let v = _mm256_fmadd_ps(w[2], _mm256_loadu_ps(b.add(row + l)), v);
        _mm256_fmadd_ps(w[3], _mm256_loadu_ps(b.add(row + c + l)), v)
    }

    /// The four weights of lane `j`, broadcast.
    #[inline(always)]
    pub(super) unsafe fn weights(t: &Taps8, j: usize) -> [__m256; 4] {
        [
            _mm256_broadcast_ss(&t.wt[0][j]),
            _mm256_broadcast_ss(&t.wt[1][j]),
            _mm256_broadcast_ss(&t.wt[2][j]),
            _mm256_broadcast_ss(&t.wt[3][j]),
        ]
    }

    /// Lane `j` of the result is the sum of the lanes of `a[j]`.
    #[inline(always)]
    pub(super) unsafe fn sums8(a: &[__m256; 8]) -> __m256 {
        let h01 = _mm256_hadd_ps(a[0], a[1]);
        let h23 = _mm256_hadd_ps(a[2], a[3]);
        let h45 = _mm256_hadd_ps(a[4], a[5]);
        let h67 = _mm256_hadd_ps(a[6], a[7]);
        let lo = _mm256_hadd_ps(h01, h23);
        let hi = _mm256_hadd_ps(h45, h67);
        _mm256_add_ps(_mm256_permute2f128_ps::<0x20>(lo, hi), _mm256_permute2f128_ps::<0x31>(lo, hi))
    }

    /// `exp(x)` in eight lanes (Cephes' single-precision polynomial after reduction by ln 2,
    /// within 2 ulp of `f32::exp` over the range the entropy uses).
    #[inline(always)]
    unsafe fn exp8(x: __m256) -> __m256 {
        let x = _mm256_max_ps(_mm256_min_ps(x, _mm256_set1_ps(88.376_26)), _mm256_set1_ps(-87.336_55));
        let n = _mm256_round_ps(
            _mm256_mul_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E)),
            _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC,
        );
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693_359_4), x);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.121_944_4e-4), r);
        let mut p = _mm256_set1_ps(1.987_569_1e-4);
        for c in [1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 1.666_666_5e-1, 0.5] {
            p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
        }
        let p = _mm256_fmadd_ps(p, _mm256_mul_ps(r, r), _mm256_add_ps(r, _mm256_set1_ps(1.0)));
        let e = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
        _mm256_mul_ps(p, _mm256_castsi256_ps(e))
    }

    /// The entropy of the softmax over `d` hypotheses of eight pixels at once: `sims[8 * k + j]`
    /// is the similarity of pixel `j` at hypothesis `k`. Writes `out.len()` (at most 8) values.
    #[inline(always)]
    pub(super) unsafe fn entropy_lanes(sims: &[f32], d: usize, out: &mut [f32]) {
        let ptr = sims.as_ptr();
        let mut mv = _mm256_set1_ps(f32::NEG_INFINITY);
        for k in 0..d {
            mv = _mm256_max_ps(mv, _mm256_loadu_ps(ptr.add(8 * k)));
        }
        let mut zs = _mm256_setzero_ps();
        let mut es = _mm256_setzero_ps();
        for k in 0..d {
            let s = _mm256_sub_ps(_mm256_loadu_ps(ptr.add(8 * k)), mv);
            let e = exp8(s);
            zs = _mm256_add_ps(zs, e);
            es = _mm256_fmadd_ps(e, s, es);
        }
        let (mut z, mut e) = ([0f32; 8], [0f32; 8]);
        _mm256_storeu_ps(z.as_mut_ptr(), zs);
        _mm256_storeu_ps(e.as_mut_ptr(), es);
        // -sum p (s - ln z) = ln z - sum(e s) / z with p = e / z.
        for (j, o) in out.iter_mut().enumerate() {
            *o = z[j].ln() - e[j] / z[j];
        }
    }

    /// # Safety
    /// The CPU must support AVX2 and FMA; `C` is a multiple of 8 (at most 32) and the job's
    /// buffers have the sizes [`super::pair_entropy`] checks.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn entropy_rows<const C: usize>(
        job: &EntropyJob<'_>,
        y0: usize,
        out: &mut [f32],
        sims: &mut Vec<f32>,
    ) {
        let (d, h, w) = (job.d, job.h, job.w);
        let row = (job.ws + 2) * C;
        let bounds = Bounds::new(job.ws, job.hs);
        sims.resize(8 * d, 0.0);
        let src = job.src.as_ptr();
        let mut t = Taps8::default();
        let (mut x, mut y) = (0usize, y0);
        let n = out.len();
        for g in (0..n).step_by(8) {
            let nn = (n - g).min(8);
            let p = y0 * w + g;
            let (xv, yv) = pixels8(&mut x, &mut y, w);
            let r = rays(job.m, xv, yv);
            for k in 0..d {
                taps8(job.m, &r, depths8(job.hyp.as_ptr().add(k * h * w + p), nn), &bounds, &mut t);
                let mut acc = [_mm256_setzero_ps(); 8];
                for (j, a) in acc.iter_mut().enumerate() {
                    // Lanes past the end sample their (in-bounds) taps against the last pixel.
                    let rp = job.refp.as_ptr().add((p + j.min(nn - 1)) * C);
                    let b = src.add(t.base[j] as usize * C);
                    let wv = weights(&t, j);
                    *a = _mm256_mul_ps(_mm256_loadu_ps(rp), bilerp(b, C, row, 0, &wv));
                    for l in (8..C).step_by(8) {
                        *a = _mm256_fmadd_ps(_mm256_loadu_ps(rp.add(l)), bilerp(b, C, row, l, &wv), *a);
                    }
                }
                _mm256_storeu_ps(sims.as_mut_ptr().add(8 * k), sums8(&acc));
            }
            entropy_lanes(sims, d, &mut out[g..g + nn]);
        }
    }

    /// 8x8 transpose: `out[c][i] = rows[i][c]`.
    #[inline(always)]
    pub(super) unsafe fn transpose8(r: [__m256; 8]) -> [__m256; 8] {
        let t0 = _mm256_unpacklo_ps(r[0], r[1]);
        let t1 = _mm256_unpackhi_ps(r[0], r[1]);
        let t2 = _mm256_unpacklo_ps(r[2], r[3]);
        let t3 = _mm256_unpackhi_ps(r[2], r[3]);
        let t4 = _mm256_unpacklo_ps(r[4], r[5]);
        let t5 = _mm256_unpackhi_ps(r[4], r[5]);
        let t6 = _mm256_unpacklo_ps(r[6], r[7]);
        let t7 = _mm256_unpackhi_ps(r[6], r[7]);
        let s0 = _mm256_shuffle_ps::<0x44>(t0, t2);
        let s1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
        let s2 = _mm256_shuffle_ps::<0x44>(t1, t3);
        let s3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
        let s4 = _mm256_shuffle_ps::<0x44>(t4, t6);
        let s5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
        let s6 = _mm256_shuffle_ps::<0x44>(t5, t7);
        let s7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
        [
            _mm256_permute2f128_ps::<0x20>(s0, s4),
            _mm256_permute2f128_ps::<0x20>(s1, s5),
            _mm256_permute2f128_ps::<0x20>(s2, s6),
            _mm256_permute2f128_ps::<0x20>(s3, s7),
            _mm256_permute2f128_ps::<0x31>(s0, s4),
            _mm256_permute2f128_ps::<0x31>(s1, s5),
            _mm256_permute2f128_ps::<0x31>(s2, s6),
            _mm256_permute2f128_ps::<0x31>(s3, s7),
        ]
    }

    /// Eight pixels' values, `[8][C]`, aligned for whole-vector access.
    #[repr(C, align(32))]
    struct Tile8<const C: usize>([[f32; C]; 8]);

    /// How many sources' taps a group of pixels holds at once.
    const SOURCES: usize = 4;

    /// # Safety
    /// As [`entropy_rows`], for the buffers [`super::accumulate_cost`] checks.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn cost_block<const C: usize>(
        job: &CostJob<'_>,
        k: usize,
        p0: usize,
        outs: &mut [&mut [f32]],
    ) {
        let (h, w) = (job.h, job.w);
        let n = outs[k - job.k0].len();
        let depth = job.hyp.as_ptr().add(k * h * w + p0);
        let mut taps: [Taps8; SOURCES] = Default::default();
        let mut tile = Tile8::<C>([[0f32; C]; 8]);
        let (mut x, mut y) = (p0 % w, p0 / w);
        for g in (0..n).step_by(8) {
            let nn = (n - g).min(8);
            let (xv, yv) = pixels8(&mut x, &mut y, w);
            let dep = depths8(depth.add(g), nn);
            // Each pixel accumulates every source in registers; sources come SOURCES at a time.
            for (chunk, group) in job.sources.chunks(SOURCES).enumerate() {
                let mut live = 0u32;
                for (t, s) in taps.iter_mut().zip(group) {
                    let bounds = Bounds::new(s.src.width, s.src.height);
                    taps8(&s.m, &rays(&s.m, xv, yv), dep, &bounds, t);
                    live |= t.valid;
                }
                for j in 0..nn {
                    let acc = tile.0[j].as_mut_ptr();
                    let mut v = [_mm256_setzero_ps(); 4];
                    if chunk > 0 {
                        for (l, v) in v.iter_mut().enumerate().take(C / 8) {
                            *v = _mm256_load_ps(acc.add(8 * l));
                        }
                    }
                    if live & (1 << j) != 0 {
                        for (t, s) in taps.iter().zip(group) {
                            if t.valid & (1 << j) == 0 {
                                continue;
                            }
                            let row = (s.src.width + 2) * C;
                            let wv = weights(t, j);
                            let b = s.src.data.as_ptr().add(t.base[j] as usize * C);
                            let wt = s.weights.as_ptr().add((p0 + g + j) * C);
                            for (l, v) in v.iter_mut().enumerate().take(C / 8) {
                                let smp = bilerp(b, C, row, 8 * l, &wv);
                                *v = _mm256_fmadd_ps(_mm256_loadu_ps(wt.add(8 * l)), smp, *v);
                            }
                        }
                    }
                    for (l, v) in v.iter().enumerate().take(C / 8) {
                        _mm256_store_ps(acc.add(8 * l), *v);
                    }
                }
            }
            if nn == 8 {
                for cb in (0..C).step_by(8) {
                    let mut r = [_mm256_setzero_ps(); 8];
                    for (j, v) in r.iter_mut().enumerate() {
                        *v = _mm256_load_ps(tile.0[j].as_ptr().add(cb));
                    }
                    for (c, v) in transpose8(r).into_iter().enumerate() {
                        let o = &mut outs[(cb + c) * job.nk + k - job.k0];
                        _mm256_storeu_ps(o.as_mut_ptr().add(g), v);
                    }
                }
            } else {
                for c in 0..C {
                    let o = &mut outs[c * job.nk + k - job.k0];
                    for j in 0..nn {
                        o[g + j] = tile.0[j][c];
                    }
                }
            }
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Isa {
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

fn entropy_rows(job: &EntropyJob<'_>, c: usize, y0: usize, out: &mut [f32], sims: &mut Vec<f32>, isa: Isa) {
    macro_rules! go {
        ($c:literal) => {{
            #[cfg(target_arch = "x86_64")]
            if isa == Isa::Avx2 {
                // SAFETY: the CPU supports AVX2 and FMA (checked by `Isa::detect`).
                unsafe { avx2::entropy_rows::<$c>(job, y0, out, sims) };
                return;
            }
            let _ = isa;
            entropy_rows_impl::<$c>(job, y0, out, sims)
        }};
    }
    match c {
        8 => go!(8),
        16 => go!(16),
        32 => go!(32),
        _ => entropy_rows_dyn(job, c, y0, out, sims),
    }
}

fn cost_block(
    job: &CostJob<'_>,
    c: usize,
    k: usize,
    p0: usize,
    tile: &mut AlignedVec,
    outs: &mut [&mut [f32]],
    isa: Isa,
) {
    macro_rules! go {
        ($c:literal) => {{
            #[cfg(target_arch = "x86_64")]
            if isa == Isa::Avx2 {
                // SAFETY: the CPU supports AVX2 and FMA (checked by `Isa::detect`).
                unsafe { avx2::cost_block::<$c>(job, k, p0, outs) };
                return;
            }
            let _ = isa;
            cost_block_impl::<$c>(job, k, p0, tile, outs)
        }};
    }
    match c {
        8 => go!(8),
        16 => go!(16),
        32 => go!(32),
        _ => cost_block_dyn(job, c, k, p0, tile, outs),
    }
}

fn check_hyp<'a>(hyp: &'a ArrayView3<'a, f32>, h: usize, w: usize) -> Result<&'a [f32]> {
    let (_, hh, ww) = hyp.dim();
    if (hh, ww) != (h, w) {
        return Err(Error::Shape(format!("hypotheses are {hh}x{ww}, the reference map is {h}x{w}")));
    }
    hyp.as_slice().ok_or_else(|| Error::Shape("warp hypotheses are not contiguous".into()))
}

/// Per reference pixel, the entropy over the hypotheses of the softmax of the similarity
/// `sum_C ref * warp(src)` (spec section 4): `src` is the source's padded map, `ref_pixels` the
/// reference's `[H * W][C]` features, `hyp` `[D, H, W]`. Writes `H * W` values into `out`.
pub fn pair_entropy(
    src: &PaddedPixels,
    ref_pixels: &[f32],
    m: &WarpMatrix,
    hyp: ArrayView3<f32>,
    out: &mut [f32],
) -> Result<()> {
    pair_entropy_with(src, ref_pixels, m, hyp, out, Isa::detect())
}

fn pair_entropy_with(
    src: &PaddedPixels,
    ref_pixels: &[f32],
    m: &WarpMatrix,
    hyp: ArrayView3<f32>,
    out: &mut [f32],
    isa: Isa,
) -> Result<()> {
    let (d, h, w) = hyp.dim();
    let c = src.channels;
    if ref_pixels.len() != h * w * c || out.len() != h * w {
        return Err(Error::Shape(format!(
            "pair entropy: reference holds {} values and the output {}; [C={c}, H={h}, W={w}] needs {} and {}",
            ref_pixels.len(),
            out.len(),
            h * w * c,
            h * w
        )));
    }
    if d == 0 || h * w == 0 {
        out.fill(0.0);
        return Ok(());
    }
    let hyp_std = hyp.as_standard_layout();
    let hyp_view = hyp_std.view();
    let hyp = check_hyp(&hyp_view, h, w)?;
    let job = EntropyJob { src: &src.data, refp: ref_pixels, m, hyp, d, h, w, hs: src.height, ws: src.width };
    let rows = (256 / w).clamp(1, h);
    out.par_chunks_mut(rows * w).enumerate().for_each_init(Vec::new, |sims, (b, o)| {
        entropy_rows(&job, c, b * rows, o, sims, isa);
    });
    Ok(())
}

/// One source of [`accumulate_cost`]: its padded map, warp matrix and per-pixel weights
/// `[H * W][C]` (the reference feature times the pair's normalised visibility).
pub struct CostSource<'a> {
    pub src: &'a PaddedPixels,
    pub m: WarpMatrix,
    pub weights: &'a [f32],
}

struct CostJob<'a> {
    sources: &'a [CostSource<'a>],
    hyp: &'a [f32],
    /// First hypothesis computed and how many.
    k0: usize,
    nk: usize,
    h: usize,
    w: usize,
}

#[inline(always)]
fn cost_block_impl<const C: usize>(
    job: &CostJob<'_>,
    k: usize,
    p0: usize,
    tile: &mut AlignedVec,
    outs: &mut [&mut [f32]],
) {
    let (h, w) = (job.h, job.w);
    let n = outs[k - job.k0].len();
    tile.reset(n * C);
    let depth = &job.hyp[k * h * w + p0..k * h * w + p0 + n];
    for s in job.sources {
        let row = (s.src.width + 2) * C;
        let (m, tr) = (&s.m.rot, &s.m.trans);
        for (i, t) in tile.chunks_exact_mut(C).enumerate() {
            let p = p0 + i;
            let (x, y) = ((p % w) as f32, (p / w) as f32);
            let dep = depth[i];
            let z = (m[2][0] * x + m[2][1] * y + m[2][2]) * dep + tr[2] + 1e-6;
            let px = ((m[0][0] * x + m[0][1] * y + m[0][2]) * dep + tr[0]) / z;
            let py = ((m[1][0] * x + m[1][1] * y + m[1][2]) * dep + tr[1]) / z;
            let tp = taps(px, py, s.src.width, s.src.height);
            if tp.wt == [0.0; 4] {
                continue;
            }
            let v = sample::<C>(&s.src.data, row, &tp);
            let wt = &s.weights[p * C..p * C + C];
            for c in 0..C {
                t[c] += wt[c] * v[c];
            }
        }
    }
    for c in 0..C {
        for (i, v) in outs[c * job.nk + k - job.k0].iter_mut().enumerate() {
            *v = tile[i * C + c];
        }
    }
}

fn cost_block_dyn(
    job: &CostJob<'_>,
    c: usize,
    k: usize,
    p0: usize,
    tile: &mut AlignedVec,
    outs: &mut [&mut [f32]],
) {
    let (h, w) = (job.h, job.w);
    let n = outs[k - job.k0].len();
    tile.reset(n * c);
    for s in job.sources {
        let row = (s.src.width + 2) * c;
        for i in 0..n {
            let p = p0 + i;
            let (px, py) = s.m.project((p % w) as f32, (p / w) as f32, job.hyp[k * h * w + p]);
            let tp = taps(px, py, s.src.width, s.src.height);
            let b = tp.base as usize * c;
            let d = &s.src.data;
            for ch in 0..c {
                let v = tp.wt[0] * d[b + ch]
                    + tp.wt[1] * d[b + c + ch]
                    + tp.wt[2] * d[b + row + ch]
                    + tp.wt[3] * d[b + row + c + ch];
                tile[i * c + ch] += s.weights[p * c + ch] * v;
            }
        }
    }
    for ch in 0..c {
        for (i, v) in outs[ch * job.nk + k - job.k0].iter_mut().enumerate() {
            *v = tile[i * c + ch];
        }
    }
}

/// The cost volume `sum_i weights_i * warp(src_i)` `[C, D, H, W]` (row-major) over the sources,
/// written into `out` (every value is overwritten). With `weights_i = ref_i * vis_i /
/// (sum_j vis_j + 1e-6)` this is the spec's `volume / (vis_sum + 1e-6)`. Parallel over
/// hypotheses and blocks of pixels; each block accumulates every source before it is stored.
pub fn accumulate_cost(sources: &[CostSource<'_>], hyp: ArrayView3<f32>, out: &mut [f32]) -> Result<()> {
    let d = hyp.dim().0;
    accumulate_cost_slices(sources, hyp, 0..d, out, d, 0)
}

/// [`accumulate_cost`] for the hypotheses `ks` only, into a slab `out` `[C, slices, H, W]`:
/// hypothesis `k` goes to slice `first + k - ks.start`; the other slices are left as they are.
pub fn accumulate_cost_slices(
    sources: &[CostSource<'_>],
    hyp: ArrayView3<f32>,
    ks: std::ops::Range<usize>,
    out: &mut [f32],
    slices: usize,
    first: usize,
) -> Result<()> {
    accumulate_cost_slices_with(sources, hyp, ks, out, slices, first, Isa::detect())
}

fn accumulate_cost_slices_with(
    sources: &[CostSource<'_>],
    hyp: ArrayView3<f32>,
    ks: std::ops::Range<usize>,
    out: &mut [f32],
    slices: usize,
    first: usize,
    isa: Isa,
) -> Result<()> {
    let (d, h, w) = hyp.dim();
    if ks.start > ks.end || ks.end > d || first + ks.len() > slices {
        return Err(Error::Shape(format!(
            "hypotheses {ks:?} of {d} do not fit slices {first}.. of a slab of {slices}"
        )));
    }
    let nk = ks.len();
    let Some(first_source) = sources.first() else {
        out.fill(0.0);
        return Ok(());
    };
    let c = first_source.src.channels;
    let need = c * slices * h * w;
    if out.len() != need {
        return Err(Error::Shape(format!(
            "cost volume holds {} values; [C={c}, D={slices}, H={h}, W={w}] needs {need}",
            out.len()
        )));
    }
    check_sources(sources, c, h, w)?;
    if need == 0 {
        return Ok(());
    }
    // Tasks are blocks of reference pixels; each runs every hypothesis and source, so the band
    // of each source it samples stays in cache from one hypothesis to the next.
    let block = 256.min(h * w);
    let blocks = (h * w).div_ceil(block);
    let mut tasks: Vec<Vec<&mut [f32]>> = (0..blocks).map(|_| Vec::with_capacity(c * nk)).collect();
    for chan in out.chunks_mut(slices * h * w) {
        for plane in chan[first * h * w..(first + nk) * h * w].chunks_mut(h * w) {
            for (b, blk) in plane.chunks_mut(block).enumerate() {
                tasks[b].push(blk);
            }
        }
    }
    run_cost_tasks(sources, hyp, ks, tasks, block, isa)
}

/// Every source has `c` channels and `h * w * c` weights, and a map small enough for the
/// kernels' 32-bit offsets.
fn check_sources(sources: &[CostSource<'_>], c: usize, h: usize, w: usize) -> Result<()> {
    for s in sources {
        if s.src.channels != c || s.weights.len() != h * w * c {
            return Err(Error::Shape(format!(
                "cost source has {} channels and {} weights; expected {c} and {}",
                s.src.channels,
                s.weights.len(),
                h * w * c
            )));
        }
        if (s.src.height + 2) * (s.src.width + 2) > u32::MAX as usize {
            return Err(Error::Shape("source feature map is too large".into()));
        }
    }
    Ok(())
}

/// [`accumulate_cost_slices`] into a slab laid out as `layout` (see [`SlabLayout`]; borders
/// are left as they are): hypothesis `k` goes to slice `first + k - ks.start`.
pub fn accumulate_cost_padded(
    sources: &[CostSource<'_>],
    hyp: ArrayView3<f32>,
    ks: std::ops::Range<usize>,
    out: &mut [f32],
    layout: SlabLayout,
    first: usize,
) -> Result<()> {
    accumulate_cost_padded_with(sources, hyp, ks, out, layout, first, Isa::detect())
}

fn accumulate_cost_padded_with(
    sources: &[CostSource<'_>],
    hyp: ArrayView3<f32>,
    ks: std::ops::Range<usize>,
    out: &mut [f32],
    layout: SlabLayout,
    first: usize,
    isa: Isa,
) -> Result<()> {
    let (d, h, w) = hyp.dim();
    let SlabLayout { c, n, wp, rows, .. } = layout;
    if ks.start > ks.end || ks.end > d || first + ks.len() > n || (layout.h, layout.w) != (h, w) {
        return Err(Error::Shape(format!(
            "hypotheses {ks:?} of {d} at {h}x{w} do not fit slices {first}.. of a {n}-slice {}x{} slab",
            layout.h, layout.w
        )));
    }
    if out.len() != layout.len() {
        return Err(Error::Shape(format!("slab of {} values; its layout needs {}", out.len(), layout.len())));
    }
    check_sources(sources, c, h, w)?;
    let nk = ks.len();
    if nk == 0 || h * w == 0 {
        return Ok(());
    }
    // One task per row: its (channel, slice) runs are contiguous in this layout.
    let mut tasks: Vec<Vec<Option<&mut [f32]>>> =
        (0..h).map(|_| (0..c * nk).map(|_| None).collect()).collect();
    for (i, line) in out.chunks_mut(wp).enumerate() {
        let (j, rest) = (i / (rows * c), i % (rows * c));
        let (yp, ch) = (rest / c, rest % c);
        if yp >= 1 && yp <= h && j >= first && j < first + nk {
            tasks[yp - 1][ch * nk + j - first] = Some(&mut line[1..1 + w]);
        }
    }
    let tasks = tasks.into_iter().map(|t| t.into_iter().flatten().collect()).collect();
    run_cost_tasks(sources, hyp, ks, tasks, w, isa)
}

/// Accumulates hypotheses `ks` into `tasks`: task `b` holds, per channel and hypothesis
/// (`[c * nk + k - ks.start]`), the outputs of reference pixels `b * block ..`.
fn run_cost_tasks(
    sources: &[CostSource<'_>],
    hyp: ArrayView3<f32>,
    ks: std::ops::Range<usize>,
    tasks: Vec<Vec<&mut [f32]>>,
    block: usize,
    isa: Isa,
) -> Result<()> {
    let (_, h, w) = hyp.dim();
    let Some(first_source) = sources.first() else {
        return Ok(());
    };
    let c = first_source.src.channels;
    let nk = ks.len();
    if tasks.iter().any(|t| t.len() != c * nk) {
        return Err(Error::Shape("cost volume tasks do not cover every channel and hypothesis".into()));
    }
    let hyp_std = hyp.as_standard_layout();
    let hyp_view = hyp_std.view();
    let hyp = check_hyp(&hyp_view, h, w)?;
    let job = CostJob { sources, hyp, k0: ks.start, nk, h, w };
    tasks.into_par_iter().enumerate().for_each_init(AlignedVec::default, |tile, (b, mut outs)| {
        for k in ks.clone() {
            cost_block(&job, c, k, b * block, tile, &mut outs, isa);
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array3;

    #[test]
    fn identity_warp_returns_the_source() {
        let id = Matrix4::identity();
        let m = WarpMatrix::new(&id, &id).unwrap();
        let src = Array3::from_shape_fn((3, 5, 7), |(c, y, x)| (c * 100 + y * 10 + x) as f32);
        let hyp = Array3::from_elem((2, 5, 7), 2.0f32);
        let out = warp(src.view(), hyp.view(), &m).unwrap();
        for ((c, _, y, x), v) in out.indexed_iter() {
            assert!((v - src[[c, y, x]]).abs() < 1e-3, "{c} {y} {x} {v}");
        }
    }

    #[test]
    fn taps_outside_are_zero() {
        let id = Matrix4::identity();
        let m = WarpMatrix::new(&id, &id).unwrap();
        let src = Array3::from_elem((1, 4, 4), 1.0f32);
        // Shift by half a pixel beyond each border: the outside taps contribute nothing.
        let mut mm = m;
        mm.trans = [-0.5, 3.5, 0.0];
        let hyp = Array3::from_elem((1, 1, 1), 1.0f32);
        let out = warp(src.view(), hyp.view(), &mm).unwrap();
        assert!((out[[0, 0, 0, 0]] - 0.25).abs() < 1e-5);
        assert_eq!(taps(f32::NAN, 0.0, 4, 4).wt, [0.0; 4]);
        assert_eq!(taps(-1.0, 0.0, 4, 4).wt, [0.0; 4]);
    }

    #[test]
    fn wrong_buffer_size_is_an_error() {
        let id = Matrix4::identity();
        let m = WarpMatrix::new(&id, &id).unwrap();
        let src = Array3::<f32>::zeros((2, 3, 3));
        let hyp = Array3::<f32>::ones((2, 3, 3));
        let mut out = vec![0f32; 5];
        assert!(warp_into(src.view(), hyp.view(), &m, &mut out).is_err());
    }

    /// Deterministic values in [-1, 1).
    struct Lcg(u64);

    impl Lcg {
        fn next(&mut self) -> f32 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((self.0 >> 40) as f32 / (1u64 << 23) as f32) - 1.0
        }
    }

    /// Every instruction set this CPU runs, the scalar reference first.
    fn isas() -> Vec<Isa> {
        let mut v = vec![Isa::Scalar];
        #[cfg(target_arch = "x86_64")]
        if Isa::detect() != Isa::Scalar {
            v.push(Isa::Avx2);
        }
        v
    }

    /// A source map, warp matrices that move samples across and beyond the image borders, and
    /// hypotheses including near-zero and negative depths.
    struct Case {
        srcs: Vec<PaddedPixels>,
        mats: Vec<WarpMatrix>,
        weights: Vec<Vec<f32>>,
        refp: Vec<f32>,
        hyp: Array3<f32>,
    }

    fn case(c: usize, d: usize, h: usize, w: usize, seed: u64) -> Case {
        let mut r = Lcg(seed);
        let (hs, ws) = (h + 3, w - 2);
        let srcs: Vec<PaddedPixels> = (0..5)
            .map(|_| {
                let a = Array3::from_shape_fn((c, hs, ws), |_| r.next());
                PaddedPixels::from_chw(a.view())
            })
            .collect();
        let mats = (0..5)
            .map(|_| WarpMatrix {
                rot: [
                    [1.0 + 0.1 * r.next(), 0.1 * r.next(), 2.0 * r.next()],
                    [0.1 * r.next(), 1.0 + 0.1 * r.next(), 2.0 * r.next()],
                    [0.01 * r.next(), 0.01 * r.next(), 1.0 + 0.1 * r.next()],
                ],
                trans: [3.0 * r.next(), 3.0 * r.next(), 0.2 * r.next()],
            })
            .collect();
        let weights = (0..5).map(|_| (0..h * w * c).map(|_| r.next()).collect()).collect();
        let refp = (0..h * w * c).map(|_| r.next()).collect();
        let hyp = Array3::from_shape_fn((d, h, w), |(k, y, x)| match (k + 3 * y + x) % 17 {
            0 => 0.0,
            1 => -0.5,
            2 => 1e-7,
            _ => 1.0 + 0.5 * r.next(),
        });
        Case { srcs, mats, weights, refp, hyp }
    }

    fn assert_close(a: &[f32], b: &[f32], what: &str) {
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= 1e-5 * (1.0 + x.abs().max(y.abs())), "{what} [{i}]: {x} vs {y}");
        }
    }

    #[test]
    fn entropy_kernels_match_the_scalar_reference() {
        for (c, d) in [(8, 8), (16, 5), (32, 12), (8, 3)] {
            for (h, w) in [(9, 13), (4, 16), (1, 7), (17, 31)] {
                let cs = case(c, d, h, w, (c * 1000 + d * 100 + h * 10 + w) as u64);
                let mut want = vec![0f32; h * w];
                pair_entropy_with(&cs.srcs[0], &cs.refp, &cs.mats[0], cs.hyp.view(), &mut want, Isa::Scalar)
                    .unwrap();
                for isa in isas() {
                    let mut got = vec![0f32; h * w];
                    pair_entropy_with(&cs.srcs[0], &cs.refp, &cs.mats[0], cs.hyp.view(), &mut got, isa)
                        .unwrap();
                    assert_close(&got, &want, &format!("entropy {isa:?} C={c} D={d} {h}x{w}"));
                }
            }
        }
    }

    #[test]
    fn cost_kernels_match_the_scalar_reference() {
        for (c, d) in [(8, 8), (16, 5), (32, 3), (8, 2)] {
            for (h, w) in [(9, 13), (4, 16), (1, 7), (17, 31)] {
                let cs = case(c, d, h, w, (c * 1000 + d * 100 + h * 10 + w) as u64 + 7);
                let sources: Vec<CostSource<'_>> = (0..5)
                    .map(|i| CostSource { src: &cs.srcs[i], m: cs.mats[i], weights: &cs.weights[i] })
                    .collect();
                let n = d + 1;
                let mut want = vec![0f32; c * n * h * w];
                accumulate_cost_slices_with(&sources, cs.hyp.view(), 1..d, &mut want, n, 2, Isa::Scalar)
                    .unwrap();
                let layout = SlabLayout::new(c, n, h, w);
                let mut want_padded = vec![0f32; layout.len()];
                accumulate_cost_padded_with(
                    &sources,
                    cs.hyp.view(),
                    1..d,
                    &mut want_padded,
                    layout,
                    2,
                    Isa::Scalar,
                )
                .unwrap();
                for isa in isas() {
                    let what = format!("cost {isa:?} C={c} D={d} {h}x{w}");
                    let mut got = vec![0f32; c * n * h * w];
                    accumulate_cost_slices_with(&sources, cs.hyp.view(), 1..d, &mut got, n, 2, isa).unwrap();
                    assert_close(&got, &want, &what);
                    let mut got = vec![0f32; layout.len()];
                    accumulate_cost_padded_with(&sources, cs.hyp.view(), 1..d, &mut got, layout, 2, isa)
                        .unwrap();
                    assert_close(&got, &want_padded, &what);
                }
            }
        }
    }

    /// A stage-sized problem with a plausible two-view geometry.
    fn stage_case(c: usize, d: usize, h: usize, w: usize, sources: usize) -> Case {
        let mut r = Lcg(5);
        let f = 1.8 * w as f64;
        let k = Matrix4::new(
            f,
            0.0,
            w as f64 / 2.0,
            0.0,
            0.0,
            f,
            h as f64 / 2.0,
            0.0,
            0.0,
            0.0,
            1.0,
            0.0,
            0.0,
            0.0,
            0.0,
            1.0,
        );
        let mats = (0..sources)
            .map(|i| {
                let a = 0.08 * (i as f64 + 1.0) * if i % 2 == 0 { 1.0 } else { -1.0 };
                let e = Matrix4::new(
                    a.cos(),
                    0.0,
                    a.sin(),
                    -600.0 * a.sin(),
                    0.0,
                    1.0,
                    0.0,
                    5.0,
                    -a.sin(),
                    0.0,
                    a.cos(),
                    600.0 * (1.0 - a.cos()),
                    0.0,
                    0.0,
                    0.0,
                    1.0,
                );
                WarpMatrix::new(&k, &(k * e)).unwrap()
            })
            .collect();
        let srcs = (0..sources)
            .map(|_| {
                let a = Array3::from_shape_fn((c, h, w), |_| r.next());
                PaddedPixels::from_chw(a.view())
            })
            .collect();
        let weights = (0..sources).map(|_| (0..h * w * c).map(|_| r.next()).collect()).collect();
        let refp = (0..h * w * c).map(|_| r.next()).collect();
        let span = if d > 16 { 510.0 } else { 40.0 };
        let hyp = Array3::from_shape_fn((d, h, w), |(k, y, x)| {
            let base =
                600.0 + 100.0 * ((x as f32 / w as f32) * 3.0).sin() * ((y as f32 / h as f32) * 2.0).cos();
            let lo = if d > 16 { 425.0 } else { base - span / 2.0 };
            lo + span * k as f32 / (d - 1) as f32
        });
        Case { srcs, mats, weights, refp, hyp }
    }

    /// Timings of the kernels at the engine's stage sizes (640x512 input, 4 sources):
    /// `cargo test --release --lib bench_warp_kernels -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn bench_warp_kernels() {
        let only: Option<usize> = std::env::var("BENCH_C").ok().and_then(|v| v.parse().ok());
        for (c, d, h, w) in [(32, 48, 64, 80), (16, 32, 128, 160), (8, 8, 256, 320)] {
            if only.is_some_and(|o| o != c) {
                continue;
            }
            let cs = stage_case(c, d, h, w, 4);
            let sources: Vec<CostSource<'_>> = (0..4)
                .map(|i| CostSource { src: &cs.srcs[i], m: cs.mats[i], weights: &cs.weights[i] })
                .collect();
            let layout = SlabLayout::new(c, d + 2, h, w);
            let mut slab = vec![0f32; layout.len()];
            let mut ent = vec![0f32; h * w];
            for isa in isas() {
                if std::env::var("BENCH_ISA").is_ok_and(|v| v != format!("{isa:?}")) {
                    continue;
                }
                let reps = 5;
                let mut te = f64::INFINITY;
                let mut tc = f64::INFINITY;
                for _ in 0..reps {
                    let t = std::time::Instant::now();
                    for i in 0..4 {
                        pair_entropy_with(&cs.srcs[i], &cs.refp, &cs.mats[i], cs.hyp.view(), &mut ent, isa)
                            .unwrap();
                    }
                    te = te.min(t.elapsed().as_secs_f64());
                    let t = std::time::Instant::now();
                    accumulate_cost_padded_with(&sources, cs.hyp.view(), 0..d, &mut slab, layout, 1, isa)
                        .unwrap();
                    tc = tc.min(t.elapsed().as_secs_f64());
                }
                println!(
                    "C={c:2} D={d:2} {w}x{h} {isa:?}: entropy {:.2} ms, cost {:.2} ms",
                    te * 1e3,
                    tc * 1e3
                );
            }
        }
    }
}
