//! Fast convolutions: Winograd's minimal filtering F(m, r) down the columns of a `kh x kw`
//! kernel (`r = kh`). Each tile of `m` output rows reads `t = m + r - 1` input rows; they are
//! transformed per plane (`B^T`, vectorised along the row), each of the `t` transformed row
//! sets is convolved with its own `1 x kw` kernel (the weights' columns through `G`) by the
//! direct tiles of [`super::tile`], and the `t` results are combined into the `m` rows (`A^T`).
//! Multiply-adds per output: `t * kw / m` per plane instead of `kh * kw` (F(4, 3): 2x fewer,
//! F(4, 7): 2.8x). One dimension only: the error of a 1D transform is far smaller than a 2D
//! one of the same tile, and the inner product stays the direct tiles' (AVX-512 and AVX2 agree
//! bit for bit; no order depends on threads). docs/performance.md has the measurements.

use std::cell::RefCell;

use rayon::prelude::*;

use super::mix::{mix, Mix};
use super::{conv_with, ConvInput, ConvOutput, ConvWeights, SendPtr, MAX_ROWS};
use crate::error::{Error, Result};
use crate::native::Isa;

/// Interpolation points, in the order tiles take them (the last point is always infinity):
/// small integers and their reciprocals keep the transforms' entries small and exact or nearly.
const POINTS: [f64; 14] =
    [0.0, 1.0, -1.0, 2.0, -2.0, 0.5, -0.5, 3.0, -3.0, 1.0 / 3.0, -1.0 / 3.0, 4.0, -4.0, 0.25];

/// Largest output rows per tile.
pub const MAX_M: usize = 6;

/// Bytes of transformed input and partial outputs one band of tile rows may hold.
const BAND_BYTES: usize = 768 << 10;

/// The three matrices of F(m, r) (Cook-Toom on [`POINTS`] and infinity).
#[derive(Debug, Clone)]
pub(super) struct Transform {
    pub(super) m: usize,
    pub(super) t: usize,
    /// `[t][t]`: transformed row `a` = `sum_k bt[a][k] * input row k`.
    bt: Vec<f32>,
    /// `[m][t]`: output row `k` = `sum_a at[k][a] * product a`.
    at: Vec<f32>,
    /// `[t][r]`, applied to the weights in f64.
    g: Vec<f64>,
}

impl Transform {
    /// F(m, r) for `1 <= m <= MAX_M`, `r >= 2`, `m + r - 2 <= POINTS.len()`.
    pub(super) fn new(m: usize, r: usize) -> Result<Self> {
        let t = m + r - 1;
        if !(1..=MAX_M).contains(&m) || r < 2 || t - 1 > POINTS.len() {
            return Err(Error::Model(format!(
                "no fast convolution F({m}, {r}): output rows 1..={MAX_M}, kernel rows from 2, \
                 at most {} points",
                POINTS.len() + 1
            )));
        }
        // Rows: the finite points' powers, then infinity (the leading coefficient).
        let vander = |cols: usize| -> Vec<f64> {
            let mut v = vec![0f64; t * cols];
            for (i, &p) in POINTS[..t - 1].iter().enumerate() {
                for j in 0..cols {
                    v[i * cols + j] = p.powi(j as i32);
                }
            }
            v[(t - 1) * cols + cols - 1] = 1.0;
            v
        };
        let vinv = invert(&vander(t), t)?;
        let vh = vander(m);
        // Correlation is the transpose of polynomial multiplication: y = Vh^T [(Vg g) . (V^-T d)].
        let bt = (0..t * t).map(|k| vinv[(k % t) * t + k / t] as f32).collect();
        let at = (0..m * t).map(|k| vh[(k % t) * m + k / t] as f32).collect();
        Ok(Self { m, t, bt, at, g: vander(r) })
    }
}

/// The inverse of the `n x n` matrix `a` (Gauss-Jordan, partial pivoting, f64).
fn invert(a: &[f64], n: usize) -> Result<Vec<f64>> {
    let mut a = a.to_vec();
    let mut inv: Vec<f64> = (0..n * n).map(|k| if k / n == k % n { 1.0 } else { 0.0 }).collect();
    for c in 0..n {
        let p = (c..n).max_by(|&i, &j| a[i * n + c].abs().total_cmp(&a[j * n + c].abs())).unwrap_or(c);
        if a[p * n + c].abs() < 1e-12 {
            return Err(Error::Model("fast convolution: interpolation points are not distinct".into()));
        }
        for k in 0..n {
            a.swap(c * n + k, p * n + k);
            inv.swap(c * n + k, p * n + k);
        }
        let d = a[c * n + c];
        for k in 0..n {
            a[c * n + k] /= d;
            inv[c * n + k] /= d;
        }
        for i in (0..n).filter(|&i| i != c) {
            let f = a[i * n + c];
            for k in 0..n {
                a[i * n + k] -= f * a[c * n + k];
                inv[i * n + k] -= f * inv[c * n + k];
            }
        }
    }
    Ok(inv)
}

/// A convolution's fast form: the transform and per transformed row set its `1 x kw` weights.
#[derive(Debug, Clone)]
pub(super) struct Fast {
    pub(super) tf: Transform,
    parts: Vec<ConvWeights>,
}

impl Fast {
    /// From `[cout][cin][kh][kw]` weights, `m` output rows per tile.
    pub(super) fn new(
        weight: &[f32],
        cout: usize,
        cin: usize,
        (kh, kw): (usize, usize),
        m: usize,
    ) -> Result<Self> {
        let tf = Transform::new(m, kh)?;
        let parts = (0..tf.t)
            .map(|a| {
                let mut u = vec![0f32; cout * cin * kw];
                for (oi, u) in u.chunks_exact_mut(kw).enumerate() {
                    for (kx, u) in u.iter_mut().enumerate() {
                        let s: f64 = (0..kh)
                            .map(|ky| tf.g[a * kh + ky] * f64::from(weight[(oi * kh + ky) * kw + kx]))
                            .sum();
                        *u = s as f32;
                    }
                }
                ConvWeights::rect(&u, cout, cin, (1, kw), None)
            })
            .collect::<Result<_>>()?;
        Ok(Self { tf, parts })
    }
}

thread_local! {
    /// Each thread's band buffers (transformed input, partial outputs, a zero row), reused
    /// across calls.
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// [`super::conv`] of `wt` through its fast form `fast` (checked by the caller: planes,
/// bounds, disjoint outputs, `h, w > 0`).
///
/// Layouts of a band of `n` tile rows: the transformed input `[plane][row][a][cols]` (row `j`
/// of tiles at `origin + j`, as the direct tiles read their taps from `origin` on), so one
/// plane's `t` transformed rows are one run and part `a` reads planes with row stride
/// `t * cols`; the parts' outputs `[o][j][a][w]` likewise.
#[allow(clippy::too_many_arguments)]
pub(super) fn conv(
    isa: Isa,
    input: &ConvInput<'_>,
    wt: &ConvWeights,
    fast: &Fast,
    h: usize,
    w: usize,
    out: ConvOutput<'_>,
    parallel: bool,
) -> Result<()> {
    let Transform { m, t, .. } = fast.tf;
    let (cin, cout) = (wt.cin, wt.cout);
    let (cols, origin) = (input.cols, input.origin);
    let tiles = h.div_ceil(m);
    // Bands of whole tiles of the parts (no phantom rows but the last band's).
    let tr = fast.parts[0].tile_rows().max(super::tile::AVX2_ROWS);
    let per_tile_row = 4 * t * (cin * cols + cout * w);
    let mut nb = (BAND_BYTES / per_tile_row.max(1)) / tr * tr;
    if parallel {
        // Enough bands for both cores (results do not depend on the bands: tiles start at
        // multiples of m from row 0 either way).
        nb = nb.min(tiles.div_ceil(4).next_multiple_of(tr));
    }
    let nb = nb.max(tr).min(tiles);
    let ptr = SendPtr(out.data.as_mut_ptr());
    let (oplanes, ostride) = (&out.planes, out.stride);
    let band = |b: usize| -> Result<()> {
        let p = ptr;
        let j0 = b * nb;
        let n = nb.min(tiles - j0);
        let vrows = origin + n + MAX_ROWS - 1;
        let (vlen, mlen) = (cin * vrows * t * cols, cout * n * t * w);
        SCRATCH.with(|s| -> Result<()> {
            let mut s = s.borrow_mut();
            if s.len() < vlen + mlen + cols {
                s.resize(vlen + mlen + cols, 0.0);
            }
            let (v, rest) = s.split_at_mut(vlen);
            let (mm, zero) = rest.split_at_mut(mlen);
            let zero = &mut zero[..cols];
            zero.fill(0.0);
            let (zero, vp) = (zero.as_ptr(), v.as_mut_ptr());
            let mut src = [std::ptr::null(); 16];
            let mut dst = [std::ptr::null_mut(); 16];
            for i in 0..cin {
                for j in 0..n {
                    for (k, s) in src.iter_mut().enumerate().take(t) {
                        let y = (j0 + j) * m + k + origin;
                        *s = if y < input.rows {
                            input.data[input.planes[i] + y * input.stride..][..cols].as_ptr()
                        } else {
                            zero
                        };
                    }
                    let at = ((i * vrows + origin + j) * t) * cols;
                    for (a, d) in dst.iter_mut().enumerate().take(t) {
                        // SAFETY: inside `v` (`at + t * cols <= vlen`).
                        *d = unsafe { vp.add(at + a * cols) };
                    }
                    let job = Mix {
                        coef: &fast.tf.bt,
                        src: &src[..t],
                        dst: &dst[..t],
                        len: cols,
                        bias: 0.0,
                        relu: false,
                    };
                    // SAFETY: the input rows hold `cols` values (`ConvInput::new` checked), the
                    // rows written are distinct runs of `v`, which the input does not share.
                    unsafe { mix(isa, &job) };
                }
            }
            let v = &*v;
            for (a, part) in fast.parts.iter().enumerate() {
                let planes = (0..cin).map(|i| i * vrows * t * cols + a * cols).collect();
                let vin = ConvInput::new(v, planes, (vrows, cols, t * cols), origin, 0)?;
                let planes = (0..cout).map(|o| (o * n * t + a) * w).collect();
                conv_with(isa, &vin, part, n, w, ConvOutput { data: mm, planes, stride: t * w }, false)?;
            }
            for (o, &plane) in oplanes.iter().enumerate() {
                for j in 0..n {
                    let at = (o * n + j) * t * w;
                    for (a, s) in src.iter_mut().enumerate().take(t) {
                        *s = mm[at + a * w..][..w].as_ptr();
                    }
                    for (k, d) in dst.iter_mut().enumerate().take(m) {
                        let y = (j0 + j) * m + k;
                        // SAFETY: the caller checked that output planes hold their h x w pixels
                        // and do not overlap; bands write disjoint rows.
                        *d = if y < h {
                            unsafe { p.0.add(plane + y * ostride) }
                        } else {
                            std::ptr::null_mut()
                        };
                    }
                    let job = Mix {
                        coef: &fast.tf.at,
                        src: &src[..t],
                        dst: &dst[..m],
                        len: w,
                        bias: wt.bias[o],
                        relu: wt.relu,
                    };
                    // SAFETY: as above; the output does not share the scratch.
                    unsafe { mix(isa, &job) };
                }
            }
            Ok(())
        })
    };
    let bands = tiles.div_ceil(nb);
    if parallel {
        (0..bands).into_par_iter().try_for_each(band)
    } else {
        (0..bands).try_for_each(band)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// F(m, r) computes a correlation exactly in f64 terms (checked in f32 on small integers).
    #[test]
    fn transforms_compute_correlations() {
        for (m, r) in [(2, 3), (4, 3), (6, 3), (2, 2), (4, 2), (4, 5), (2, 7), (4, 7), (2, 11)] {
            let tf = Transform::new(m, r).unwrap();
            let t = tf.t;
            let d: Vec<f64> = (0..t).map(|k| (k as f64 * 0.37).sin()).collect();
            let g: Vec<f64> = (0..r).map(|k| (k as f64 * 1.3 + 0.2).cos()).collect();
            let u: Vec<f64> = (0..t).map(|a| (0..r).map(|k| tf.g[a * r + k] * g[k]).sum()).collect();
            let v: Vec<f64> =
                (0..t).map(|a| (0..t).map(|k| f64::from(tf.bt[a * t + k]) * d[k]).sum()).collect();
            for k in 0..m {
                let y: f64 = (0..t).map(|a| f64::from(tf.at[k * t + a]) * u[a] * v[a]).sum();
                let want: f64 = (0..r).map(|j| g[j] * d[k + j]).sum();
                assert!((y - want).abs() < 1e-5 * (1.0 + want.abs()), "F({m},{r}) row {k}: {y} vs {want}");
            }
        }
        assert!(Transform::new(0, 3).is_err());
        assert!(Transform::new(4, 1).is_err());
        assert!(Transform::new(8, 11).is_err());
    }
}
