//! Homography warping of source features onto the reference view for every depth hypothesis
//! (spec section 4, "Warp").

use nalgebra::Matrix4;
use ndarray::{Array4, ArrayView3};
use rayon::prelude::*;

use crate::camera::Camera;
use crate::conv::SlabLayout;
use crate::error::{Error, Result};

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

/// A zero-initialised `f32` buffer whose first element is 64-byte aligned, so that pixel-major
/// rows of 8 or 16 channels never straddle cache lines.
#[derive(Debug, Clone, Default)]
pub struct AlignedVec {
    buf: Vec<f32>,
    off: usize,
    len: usize,
}

impl AlignedVec {
    /// `len` zeros.
    pub fn zeros(len: usize) -> Self {
        let buf = vec![0f32; len + 16];
        let off = (buf.as_ptr() as usize).wrapping_neg() % 64 / std::mem::size_of::<f32>();
        Self { buf, off, len }
    }
}

impl AlignedVec {
    /// Make it `len` zeros, keeping the allocation when it is large enough.
    fn reset(&mut self, len: usize) {
        if self.buf.len() < len + 16 {
            *self = Self::zeros(len);
        } else {
            self.len = len;
            self.fill(0.0);
        }
    }
}

impl std::ops::Deref for AlignedVec {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.buf[self.off..self.off + self.len]
    }
}

impl std::ops::DerefMut for AlignedVec {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.buf[self.off..self.off + self.len]
    }
}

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
        let wp = w + 2;
        let mut data = AlignedVec::zeros((h + 2) * wp * c);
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
}

/// `[H * W][C]` pixel-major copy of `c` maps of `h x w` given by rows: `row(channel, y)`.
pub fn pixel_major_rows<'a>(
    c: usize,
    h: usize,
    w: usize,
    row: impl Fn(usize, usize) -> &'a [f32] + Sync,
) -> AlignedVec {
    let mut out = AlignedVec::zeros(h * w * c);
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

/// AVX2 + FMA versions of the fused kernels: per sample, the four taps are `C / 8` vectors each.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{entropy_of, taps, AlignedVec, CostJob, EntropyJob};

    /// The bilinear sample of lanes `l..l + 8` at padded pixel `base` (`row` floats per padded
    /// row): `nw, ne, sw, se` in grid_sample's order.
    #[inline(always)]
    unsafe fn bilerp(b: *const f32, c: usize, row: usize, l: usize, w: &[__m256; 4]) -> __m256 {
        let v = _mm256_mul_ps(w[0], _mm256_loadu_ps(b.add(l)));
        let v = _mm256_fmadd_ps(w[1], _mm256_loadu_ps(b.add(c + l)), v);
        let v = _mm256_fmadd_ps(w[2], _mm256_loadu_ps(b.add(row + l)), v);
        _mm256_fmadd_ps(w[3], _mm256_loadu_ps(b.add(row + c + l)), v)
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

    /// [`entropy_of`] for `sims.len()` a multiple of 8, one exponential per hypothesis.
    #[inline(always)]
    unsafe fn entropy8(sims: &[f32]) -> f32 {
        let ptr = sims.as_ptr();
        let n = sims.len();
        let mut mv = _mm256_set1_ps(f32::NEG_INFINITY);
        for k in (0..n).step_by(8) {
            mv = _mm256_max_ps(mv, _mm256_loadu_ps(ptr.add(k)));
        }
        let m = {
            let h = _mm_max_ps(_mm256_castps256_ps128(mv), _mm256_extractf128_ps(mv, 1));
            let h = _mm_max_ps(h, _mm_movehl_ps(h, h));
            _mm_cvtss_f32(_mm_max_ss(h, _mm_shuffle_ps(h, h, 1)))
        };
        let mm = _mm256_set1_ps(m);
        let mut zs = _mm256_setzero_ps();
        let mut es = _mm256_setzero_ps();
        for k in (0..n).step_by(8) {
            let d = _mm256_sub_ps(_mm256_loadu_ps(ptr.add(k)), mm);
            let e = exp8(d);
            zs = _mm256_add_ps(zs, e);
            es = _mm256_fmadd_ps(e, d, es);
        }
        // -sum p (d - ln z) = ln z - sum(e d) / z with p = e / z.
        let z = hsum(zs);
        z.ln() - hsum(es) / z
    }

    #[inline(always)]
    unsafe fn hsum(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
        _mm_cvtss_f32(s)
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
        let m = &job.m.rot;
        let tr = &job.m.trans;
        sims.resize(d, 0.0);
        let src = job.src.as_ptr();
        let (mut x, mut y) = (0usize, y0);
        for (i, o) in out.iter_mut().enumerate() {
            let p = y0 * w + i;
            let (xf, yf) = (x as f32, y as f32);
            let r0 = m[0][0] * xf + m[0][1] * yf + m[0][2];
            let r1 = m[1][0] * xf + m[1][1] * yf + m[1][2];
            let r2 = m[2][0] * xf + m[2][1] * yf + m[2][2];
            let rp = job.refp.as_ptr().add(p * C);
            let mut rv = [_mm256_setzero_ps(); 4];
            for (l, r) in rv.iter_mut().enumerate().take(C / 8) {
                *r = _mm256_loadu_ps(rp.add(8 * l));
            }
            for (k, s) in sims.iter_mut().enumerate() {
                let dep = *job.hyp.get_unchecked(k * h * w + p);
                let z = r2 * dep + tr[2] + 1e-6;
                let t = taps((r0 * dep + tr[0]) / z, (r1 * dep + tr[1]) / z, job.ws, job.hs);
                let wv = [
                    _mm256_set1_ps(t.wt[0]),
                    _mm256_set1_ps(t.wt[1]),
                    _mm256_set1_ps(t.wt[2]),
                    _mm256_set1_ps(t.wt[3]),
                ];
                let b = src.add(t.base as usize * C);
                let mut acc = _mm256_mul_ps(rv[0], bilerp(b, C, row, 0, &wv));
                for (l, r) in rv.iter().enumerate().take(C / 8).skip(1) {
                    acc = _mm256_fmadd_ps(*r, bilerp(b, C, row, 8 * l, &wv), acc);
                }
                *s = hsum(acc);
            }
            *o = if d % 8 == 0 { entropy8(sims) } else { entropy_of(sims) };
            x += 1;
            if x == w {
                x = 0;
                y += 1;
            }
        }
    }

    /// # Safety
    /// As [`entropy_rows`], for the buffers [`super::accumulate_cost`] checks.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn cost_block<const C: usize>(
        job: &CostJob<'_>,
        k: usize,
        p0: usize,
        tile: &mut AlignedVec,
        outs: &mut [&mut [f32]],
    ) {
        let (h, w) = (job.h, job.w);
        let n = outs[k - job.k0].len();
        tile.reset(n * C);
        let tp = tile.as_mut_ptr();
        let depth = job.hyp.as_ptr().add(k * h * w + p0);
        for s in job.sources {
            let row = (s.src.width + 2) * C;
            let src = s.src.data.as_ptr();
            let wts = s.weights.as_ptr();
            let (m, tr) = (&s.m.rot, &s.m.trans);
            let (mut x, mut y) = (p0 % w, p0 / w);
            for i in 0..n {
                let (xf, yf) = (x as f32, y as f32);
                x += 1;
                if x == w {
                    x = 0;
                    y += 1;
                }
                let dep = *depth.add(i);
                let z = (m[2][0] * xf + m[2][1] * yf + m[2][2]) * dep + tr[2] + 1e-6;
                let px = ((m[0][0] * xf + m[0][1] * yf + m[0][2]) * dep + tr[0]) / z;
                let py = ((m[1][0] * xf + m[1][1] * yf + m[1][2]) * dep + tr[1]) / z;
                let t = taps(px, py, s.src.width, s.src.height);
                if t.wt == [0.0; 4] {
                    continue;
                }
                let wv = [
                    _mm256_set1_ps(t.wt[0]),
                    _mm256_set1_ps(t.wt[1]),
                    _mm256_set1_ps(t.wt[2]),
                    _mm256_set1_ps(t.wt[3]),
                ];
                let b = src.add(t.base as usize * C);
                let wt = wts.add((p0 + i) * C);
                let acc = tp.add(i * C);
                for l in (0..C).step_by(8) {
                    let v = bilerp(b, C, row, l, &wv);
                    _mm256_storeu_ps(
                        acc.add(l),
                        _mm256_fmadd_ps(_mm256_loadu_ps(wt.add(l)), v, _mm256_loadu_ps(acc.add(l))),
                    );
                }
            }
        }
        for c in 0..C {
            for (i, v) in outs[c * job.nk + k - job.k0].iter_mut().enumerate() {
                *v = *tile.get_unchecked(i * C + c);
            }
        }
    }
}

fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

fn entropy_rows(job: &EntropyJob<'_>, c: usize, y0: usize, out: &mut [f32], sims: &mut Vec<f32>, avx2: bool) {
    macro_rules! go {
        ($c:literal) => {{
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: the CPU supports AVX2 and FMA (checked by `has_avx2`).
                unsafe { avx2::entropy_rows::<$c>(job, y0, out, sims) };
                return;
            }
            let _ = avx2;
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
    let avx2 = has_avx2();
    let rows = (256 / w).clamp(1, h);
    out.par_chunks_mut(rows * w).enumerate().for_each_init(Vec::new, |sims, (b, o)| {
        entropy_rows(&job, c, b * rows, o, sims, avx2);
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
    run_cost_tasks(sources, hyp, ks, tasks, block)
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
    let (d, h, w) = hyp.dim();
    let SlabLayout { c, n, wp, rows, .. } = layout;
    if ks.start > ks.end || ks.end > d || first + ks.len() > n || (layout.h, layout.w) != (h, w) {
        return Err(Error::Shape(format!(
            "hypotheses {ks:?} of {d} at {h}x{w} do not fit slices {first}.. of a {n}-slice {}x{} slab",
            layout.h, layout.w
        )));
    }
    if out.len() != layout.len()
        || sources.iter().any(|s| s.src.channels != c || s.weights.len() != h * w * c)
    {
        return Err(Error::Shape(format!(
            "slab of {} values for {c} channels, or sources of other channel counts",
            out.len()
        )));
    }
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
    run_cost_tasks(sources, hyp, ks, tasks, w)
}

/// Accumulates hypotheses `ks` into `tasks`: task `b` holds, per channel and hypothesis
/// (`[c * nk + k - ks.start]`), the outputs of reference pixels `b * block ..`.
fn run_cost_tasks(
    sources: &[CostSource<'_>],
    hyp: ArrayView3<f32>,
    ks: std::ops::Range<usize>,
    tasks: Vec<Vec<&mut [f32]>>,
    block: usize,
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
    let avx2 = has_avx2();
    tasks.into_par_iter().enumerate().for_each_init(AlignedVec::default, |tile, (b, mut outs)| {
        for k in ks.clone() {
            macro_rules! go {
                ($c:literal) => {{
                    #[cfg(target_arch = "x86_64")]
                    if avx2 {
                        // SAFETY: the CPU supports AVX2 and FMA (checked by `has_avx2`).
                        unsafe { avx2::cost_block::<$c>(&job, k, b * block, tile, &mut outs) };
                        continue;
                    }
                    let _ = avx2;
                    cost_block_impl::<$c>(&job, k, b * block, tile, &mut outs)
                }};
            }
            match c {
                8 => go!(8),
                16 => go!(16),
                32 => go!(32),
                _ => cost_block_dyn(&job, c, k, b * block, tile, &mut outs),
            }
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
}
