//! AVX2 + FMA versions of the fused kernels. The coordinates and taps of eight samples (eight
//! reference pixels at one hypothesis) are formed at once in vector lanes; each sample's four
//! taps are then `C / 8` vectors each.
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
        let a = _mm256_add_ps(_mm256_mul_ps(_mm256_set1_ps(r[0]), x), _mm256_mul_ps(_mm256_set1_ps(r[1]), y));
        *o = _mm256_add_ps(a, _mm256_set1_ps(r[2]));
    }
    out
}

/// The taps of the rays `r` at depths `dep` (eight lanes), as [`super::taps`] of
/// [`WarpMatrix::project`]: the same operations, so the same values.
#[inline(always)]
pub(super) unsafe fn taps8(m: &WarpMatrix, r: &[__m256; 3], dep: __m256, b: &Bounds, t: &mut Taps8) {
    let tr = &m.trans;
    let z =
        _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(r[2], dep), _mm256_set1_ps(tr[2])), _mm256_set1_ps(1e-6));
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
    let base = _mm256_add_epi32(_mm256_mullo_epi32(_mm256_cvttps_epi32(y1), b.row), _mm256_cvttps_epi32(x1));
    _mm256_store_si256(t.base.as_mut_ptr().cast(), _mm256_and_si256(base, _mm256_castps_si256(valid)));
    t.valid = _mm256_movemask_ps(valid) as u32;
}

/// Pixel coordinates of reference pixels `x, y ..` (row-major, `w` per row) in eight lanes,
/// advancing `(x, y)` by eight; lanes past the end repeat earlier pixels.
#[inline(always)]
pub(super) unsafe fn pixels8(x: &mut usize, y: &mut usize, w: usize) -> (__m256, __m256) {
    if *x + 8 <= w {
        let xv =
            _mm256_add_ps(_mm256_set1_ps(*x as f32), _mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0));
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
