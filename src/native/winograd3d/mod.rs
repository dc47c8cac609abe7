//! Winograd F(2x2x2, 3x3x3): the stride-1 3x3x3 convolutions of the 3D U-Nets (`conv0` on the
//! cost volume, `conv2`, `conv4`, `conv6`) with 64 multiply-adds per 8 outputs and channel pair
//! instead of 216 (3.4x fewer). Each tile of 2x2x2 outputs reads 4x4x4 inputs, transformed per
//! input channel by `B^T` along depth, rows and columns (additions only); per transformed
//! position the 64 products are one small matrix product over the channels (`gemm`, vectorised
//! along tiles); `A^T` folds the 64 back into 8 outputs, plus bias and ReLU. The transforms'
//! coefficients are 0 and +-1, so they round the same at every width; the products are chains
//! of fused multiply-adds in channel order: AVX-512, AVX2 and the portable loop agree bit for
//! bit, and no result depends on bands or threads. The weights go through `G` in f64.

use std::cell::RefCell;

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::native::Isa;

mod gemm;
use gemm::{gemm, Gemm, TILE_ALIGN};

/// Transformed positions of a tile.
const P: usize = 64;
/// Bytes of transformed inputs, products and kept slices one band of tiles may hold (about L2).
const BAND_BYTES: usize = 2 << 20;
/// Values per tile and input channel kept from one depth pair to the next: two slices through
/// the column and row transforms (16 each).
const KEPT: usize = 32;
/// Tile rows a strip aims for, so that its `2 * nty + 2` source rows are few more than the
/// `2 * nty` it outputs (the columns are split into narrower strips to afford them).
const ROWS_AIM: usize = 4;

/// The strips of `nty` tile rows by `nt` tile columns that cover an `h x w` plane's 2x2 tiles
/// (the columns padded to [`TILE_ALIGN`]), row of strips after row.
fn strips_of((h, w): (usize, usize), (nt, nty): (usize, usize)) -> Vec<Band> {
    let tiles_x = w.div_ceil(2).div_ceil(TILE_ALIGN) * TILE_ALIGN;
    let mut strips = Vec::new();
    for ty0 in (0..h.div_ceil(2)).step_by(nty) {
        for tx0 in (0..tiles_x).step_by(nt) {
            strips.push(Band {
                zb: 0,
                ty0,
                nty: nty.min(h.div_ceil(2) - ty0),
                tx0,
                nt: nt.min(tiles_x - tx0),
            });
        }
    }
    strips
}

/// Tiles per row `nt` and tile rows `nty` of a strip for these channels and sides: within
/// `band_bytes`, about [`ROWS_AIM`] tile rows deep, the tile columns split evenly.
fn band_shape(cin: usize, cout: usize, (h, w): (usize, usize), band_bytes: usize) -> (usize, usize) {
    let tiles_x = w.div_ceil(2).div_ceil(TILE_ALIGN) * TILE_ALIGN;
    let budget = (band_bytes / (4 * (P * (cin + cout) + KEPT * cin))).max(TILE_ALIGN);
    let rows_all = h.div_ceil(2);
    let aim = (budget / TILE_ALIGN).clamp(1, ROWS_AIM.min(rows_all));
    let per_row = (budget / aim / TILE_ALIGN * TILE_ALIGN).max(TILE_ALIGN);
    let strips = tiles_x.div_ceil(per_row);
    let nt = (tiles_x / TILE_ALIGN).div_ceil(strips) * TILE_ALIGN;
    (nt, (budget / nt).clamp(1, rows_all))
}

/// `G` of F(2, 3): a 3-tap kernel to its 4 transformed taps.
const G: [[f64; 3]; 4] = [[1.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0.0, 0.0, 1.0]];

/// A 3x3x3 convolution's weights through `G` in every dimension.
#[derive(Debug, Clone)]
pub(crate) struct Wino3 {
    pub(crate) cin: usize,
    pub(crate) cout: usize,
    /// `[P][cin][cout]`.
    u: Vec<f32>,
    bias: Vec<f32>,
    relu: bool,
}

impl Wino3 {
    /// From `[cout][cin][3][3][3]` weights and `cout` biases.
    pub(crate) fn new(weight: &[f32], cout: usize, cin: usize, bias: &[f32], relu: bool) -> Result<Self> {
        if weight.len() != cout * cin * 27 || bias.len() != cout || cout == 0 || cin == 0 {
            return Err(Error::Model(format!(
                "3D Winograd: {} weights and {} biases do not fit {cout}x{cin}x3x3x3",
                weight.len(),
                bias.len()
            )));
        }
        let mut u = vec![0f32; P * cin * cout];
        for co in 0..cout {
            for ci in 0..cin {
                let k = &weight[(co * cin + ci) * 27..][..27];
                for p in 0..P {
                    let (a, b, c) = (p / 16, (p / 4) % 4, p % 4);
                    let mut s = 0f64;
                    for t in 0..27 {
                        s += G[a][t / 9] * G[b][(t / 3) % 3] * G[c][t % 3] * f64::from(k[t]);
                    }
                    u[(p * cin + ci) * cout + co] = s as f32;
                }
            }
        }
        Ok(Self { cin, cout, u, bias: bias.to_vec(), relu })
    }
}

/// Where the input's rows are: `at(ci, slice, row)` is the offset in `data` of padded column 0
/// of that padded row (slice and row 0 are the zero border before the first), or `None` where
/// the row is all zero; each row holds `w + 2` values, the first and last zero.
pub(crate) struct Source<'a> {
    pub(crate) data: &'a [f32],
    pub(crate) at: &'a (dyn Fn(usize, usize, usize) -> Option<usize> + Sync),
}

/// Where the output goes: `at(co, slice, y)` is the offset in `data` of output row `y` of
/// channel `co` in `slice` (`w` values, unpadded coordinates).
pub(crate) struct Sink<'a> {
    pub(crate) data: &'a mut [f32],
    pub(crate) at: &'a (dyn Fn(usize, usize, usize) -> usize + Sync),
}

/// Stores one output row's values: `(co, slice, y, values)`.
type Put<'a> = &'a dyn Fn(usize, usize, usize, &[f32]);

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: bands write disjoint output pixels (rows checked disjoint in `conv3`).
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

/// A block of tiles: depth pair `zb`, tile rows `ty0..ty0 + nty`, tile columns `tx0..tx0 + nt`.
#[derive(Clone, Copy)]
struct Band {
    zb: usize,
    ty0: usize,
    nty: usize,
    tx0: usize,
    nt: usize,
}

thread_local! {
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// `out[co](s, y, x) = act(bias[co] + sum w[co][ci][kd][kh][kx] * in[ci](s + kd - 1, y + kh - 1, x + kx - 1))`
/// for the `d x h x w` volume (zero outside it).
pub(crate) fn conv3(
    isa: Isa,
    src: &Source<'_>,
    wt: &Wino3,
    dims: (usize, usize, usize),
    out: Sink<'_>,
) -> Result<()> {
    conv3_in(isa, src, wt, dims, out, BAND_BYTES)
}

/// [`conv3`] with strips sized for `band_bytes` (the results do not depend on it).
fn conv3_in(
    isa: Isa,
    src: &Source<'_>,
    wt: &Wino3,
    (d, h, w): (usize, usize, usize),
    out: Sink<'_>,
    band_bytes: usize,
) -> Result<()> {
    if d == 0 || h == 0 || w == 0 {
        return Ok(());
    }
    for ci in 0..wt.cin {
        for s in 0..d + 2 {
            for y in 0..h + 2 {
                if (src.at)(ci, s, y).is_some_and(|o| o + w + 2 > src.data.len()) {
                    return Err(Error::Model("3D Winograd: input row outside its buffer".into()));
                }
            }
        }
    }
    let mut starts: Vec<usize> = (0..wt.cout)
        .flat_map(|co| (0..d).flat_map(move |s| (0..h).map(move |y| (co, s, y))))
        .map(|(co, s, y)| (out.at)(co, s, y))
        .collect();
    starts.sort_unstable();
    if starts.windows(2).any(|p| p[1] - p[0] < w) || starts.last().is_some_and(|&o| o + w > out.data.len()) {
        return Err(Error::Model("3D Winograd: output rows overlap or leave their buffer".into()));
    }
    let (cin, cout) = (wt.cin, wt.cout);
    let (nt, nty) = band_shape(cin, cout, (h, w), band_bytes);
    let strips = strips_of((h, w), (nt, nty));
    let ptr = SendPtr(out.data.as_mut_ptr());
    let at = out.at;
    // A strip runs its depth pairs in order on one thread: the two slices a pair shares with
    // the next stay transformed (`kept`), so every source row is read once per strip.
    strips.par_iter().for_each(|&strip| {
        SCRATCH.with(|s| {
            let mut s = s.borrow_mut();
            let t = strip.nty * strip.nt;
            let need = (P * (cin + cout) + KEPT * cin) * t + scratch_len(strip);
            if s.len() < need {
                s.resize(need, 0.0);
            }
            let (v, rest) = s.split_at_mut(P * cin * t);
            let (m, rest) = rest.split_at_mut(P * cout * t);
            let (kept, rest) = rest.split_at_mut(KEPT * cin * t);
            for zb in 0..d.div_ceil(2) {
                let b = Band { zb, ..strip };
                levels::input(isa, src, b, (d, h, w), cin, v, kept, rest);
                products(isa, wt, v, m, t);
                let p = ptr;
                let x0 = 2 * b.tx0;
                levels::output(isa, m, wt, b, (d, h, w), rest, &|co, s, y, vals| {
                    // SAFETY: rows in bounds and disjoint (checked above), `x0 + vals.len() <= w`;
                    // strips cover disjoint tiles.
                    unsafe {
                        std::ptr::copy_nonoverlapping(vals.as_ptr(), p.0.add(at(co, s, y) + x0), vals.len())
                    }
                });
            }
        })
    });
    Ok(())
}

/// `B^T` of F(2, 3) along four rows: `[d0 - d2, d1 + d2, d2 - d1, d1 - d3]` into `o`.
#[inline(always)]
fn bt_rows(d: [&[f32]; 4], o: [&mut [f32]; 4]) {
    let n = o[0].len();
    let (d0, d1, d2, d3) = (&d[0][..n], &d[1][..n], &d[2][..n], &d[3][..n]);
    let [o0, o1, o2, o3] = o;
    let (o1, o2, o3) = (&mut o1[..n], &mut o2[..n], &mut o3[..n]);
    for j in 0..n {
        o0[j] = d0[j] - d2[j];
        o1[j] = d1[j] + d2[j];
        o2[j] = d2[j] - d1[j];
        o3[j] = d1[j] - d3[j];
    }
}

/// `A^T` of F(2, 3) along four rows: `[m0 + m1 + m2, m1 - m2 - m3]` into `o`.
#[inline(always)]
fn at_rows(m: [&[f32]; 4], o: [&mut [f32]; 2]) {
    let n = o[0].len();
    let (m0, m1, m2, m3) = (&m[0][..n], &m[1][..n], &m[2][..n], &m[3][..n]);
    let [o0, o1] = o;
    let o1 = &mut o1[..n];
    for j in 0..n {
        o0[j] = m0[j] + m1[j] + m2[j];
        o1[j] = m1[j] - m2[j] - m3[j];
    }
}

/// Rows `r0 + k * step` (k < N) of `n` values of `buf`, mutable.
#[inline(always)]
fn rows_mut<const N: usize>(buf: &mut [f32], r0: usize, step: usize, n: usize) -> [&mut [f32]; N] {
    buf.get_disjoint_mut(std::array::from_fn(|k| (r0 + k * step) * n..(r0 + k * step + 1) * n))
        .expect("disjoint rows")
}

/// Rows `r0 + k * step` (k < 4) of `n` values of `buf`.
#[inline(always)]
fn rows4(buf: &[f32], r0: usize, step: usize, n: usize) -> [&[f32]; 4] {
    std::array::from_fn(|k| &buf[(r0 + k * step) * n..(r0 + k * step + 1) * n])
}

/// Fetches the cache lines of the first `n` values of `v` towards L1 (never faults).
#[inline(always)]
fn prefetch(v: &[f32], n: usize) {
    #[cfg(target_arch = "x86_64")]
    for k in (0..n.min(v.len())).step_by(16) {
        // SAFETY: prefetching has no effect on memory and `v[k]` is in bounds.
        #[allow(unused_unsafe)]
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
                v.as_ptr().add(k) as *const i8
            )
        };
    }
}

/// Values of scratch [`input_transform`] and [`output_transform`] need for band `b`.
fn scratch_len(b: Band) -> usize {
    let (nt, t) = (b.nt, b.nty * b.nt);
    let input = (2 * nt + 2) + 2 * (nt + 1) + 4 * (2 * b.nty + 2) * nt + 64 * t;
    input.max(32 * t + 16 * t + 2 * t + 2 * nt)
}

/// The band's transformed inputs `v` `[P][cin][nty * nt]`: per slice columns first (each
/// padded row split into even and odd columns, so tile `j` is lane `j`), then rows, each a pass
/// over whole rows of tiles, then depth. The band's first two slices come from `kept`
/// `[cin][2][16][nty * nt]` unless it is a strip's first depth pair (`zb == 0`); its last two go
/// there for the next pair.
#[inline(always)]
fn input_transform(
    src: &Source<'_>,
    b: Band,
    (d, h, w): (usize, usize, usize),
    cin: usize,
    v: &mut [f32],
    kept: &mut [f32],
    scratch: &mut [f32],
) {
    let (nt, nty) = (b.nt, b.nty);
    let t = nty * nt;
    let cols = 2 * nt + 2;
    // Padded rows the band reads, split by parity: row 2i + par at half `par`, index i.
    let half = nty + 1;
    let (raw, rest) = scratch.split_at_mut(cols);
    let (eo, rest) = rest.split_at_mut(2 * (nt + 1));
    // xt[c][par][i][j]: column transform c of row 2i + par of one slice.
    let (xt, rest) = rest.split_at_mut(4 * 2 * half * nt);
    // yt[k][bb][c][ty][j] of slice 2 zb + k.
    let yt = &mut rest[..64 * t];
    let x0 = 2 * b.tx0;
    // Columns of the padded row this band reads (beyond `w + 2` is zero).
    let valid = (w + 2).saturating_sub(x0).min(cols);
    let fresh = b.zb == 0;
    for ci in 0..cin {
        for k in if fresh { 0 } else { 2 }..4 {
            let s = 2 * b.zb + k;
            for r in 0..2 * half {
                let yp = 2 * b.ty0 + r;
                // The same row of the next channel, a stream the hardware cannot guess.
                if let Some(o) =
                    (ci + 1 < cin && yp < h + 2 && s < d + 2).then(|| (src.at)(ci + 1, s, yp)).flatten()
                {
                    prefetch(&src.data[(o + x0).min(src.data.len())..], valid);
                }
                let row: &[f32] = match (yp < h + 2 && s < d + 2).then(|| (src.at)(ci, s, yp)).flatten() {
                    Some(o) if valid == cols => &src.data[o + x0..o + x0 + cols],
                    Some(o) => {
                        raw[..valid].copy_from_slice(&src.data[o + x0..o + x0 + valid]);
                        raw[valid..].fill(0.0);
                        raw
                    }
                    None => {
                        raw.fill(0.0);
                        raw
                    }
                };
                let (e, o) = eo.split_at_mut(nt + 1);
                let (e, o) = (&mut e[..nt + 1], &mut o[..nt + 1]);
                let row = &row[..2 * nt + 2];
                for j in 0..nt + 1 {
                    e[j] = row[2 * j];
                    o[j] = row[2 * j + 1];
                }
                // Tile j reads columns 2j .. 2j + 3 = e[j], o[j], e[j + 1], o[j + 1].
                let out = rows_mut::<4>(xt, (r % 2) * half + r / 2, 2 * half, nt);
                bt_rows([&e[..nt], &o[..nt], &e[1..], &o[1..]], out);
            }
            // Rows: tile row ty reads rows 2ty .. 2ty + 3 = even[ty], odd[ty], even[ty + 1], odd[ty + 1].
            for c in 0..4 {
                let base = c * 2 * half * nt;
                let (ev, od) = (&xt[base..base + half * nt], &xt[base + half * nt..base + 2 * half * nt]);
                let out = rows_mut::<4>(yt, k * 16 + c, 4, t);
                bt_rows([&ev[..t], &od[..t], &ev[nt..], &od[nt..]], out);
            }
        }
        // Depth, into v[(a * 16 + q)][ci][..].
        let kept = &mut kept[ci * KEPT * t..(ci + 1) * KEPT * t];
        let (lo, hi) = yt.split_at(32 * t);
        let lo: &[f32] = if fresh { lo } else { kept };
        for q in 0..16 {
            let dd =
                [&lo[q * t..][..t], &lo[(16 + q) * t..][..t], &hi[q * t..][..t], &hi[(16 + q) * t..][..t]];
            let o0 = (q * cin + ci) * t;
            let out = v
                .get_disjoint_mut(std::array::from_fn(|a| o0 + a * 16 * cin * t..o0 + a * 16 * cin * t + t))
                .expect("disjoint rows");
            bt_rows(dd, out);
        }
        // Slices 2 zb + 2 and 2 zb + 3 open the next pair.
        if 2 * b.zb + 2 < d {
            kept.copy_from_slice(hi);
        }
    }
}

/// The band's outputs from its products `m` `[P][cout][nty * nt]`, through `put(co, s, y,
/// values)` (the row's values from `x = 2 * tx0` on): depth first, then rows, then columns,
/// each a pass over all the band's tiles.
#[inline(always)]
fn output_transform(
    m: &[f32],
    wt: &Wino3,
    b: Band,
    (d, h, w): (usize, usize, usize),
    scratch: &mut [f32],
    put: Put<'_>,
) {
    let nt = b.nt;
    let t = b.nty * nt;
    let cout = wt.cout;
    let (zt, rest) = scratch.split_at_mut(32 * t);
    let (yt, rest) = rest.split_at_mut(16 * t);
    let (xt, rest) = rest.split_at_mut(2 * t);
    let row = &mut rest[..2 * nt];
    let x0 = 2 * b.tx0;
    let count = w.saturating_sub(x0).min(2 * nt);
    for co in 0..cout {
        let bias = wt.bias[co];
        let rows = |p: usize| &m[(p * cout + co) * t..][..t];
        // Depth: zt[l * 16 + bb * 4 + c].
        for q in 0..16 {
            let [o0, o1] = rows_mut::<2>(zt, q, 16, t);
            at_rows([rows(q), rows(16 + q), rows(32 + q), rows(48 + q)], [o0, o1]);
        }
        // Rows: yt[(l * 2 + i) * 4 + c].
        for l in 0..2 {
            for c in 0..4 {
                let out = rows_mut::<2>(yt, l * 8 + c, 4, t);
                at_rows(rows4(zt, l * 16 + c, 4, t), out);
            }
        }
        // Columns, then bias and ReLU, interleaved into the output rows.
        for l in 0..2 {
            let s = 2 * b.zb + l;
            for i in 0..2 {
                if s >= d {
                    continue;
                }
                let out = rows_mut::<2>(xt, 0, 1, t);
                at_rows(rows4(yt, (l * 2 + i) * 4, 1, t), out);
                let (e, f) = xt.split_at(t);
                for ty in 0..b.nty {
                    let y = 2 * (b.ty0 + ty) + i;
                    if y >= h {
                        continue;
                    }
                    let (e, f) = (&e[ty * nt..][..nt], &f[ty * nt..][..nt]);
                    for (j, pair) in row.chunks_exact_mut(2).enumerate() {
                        pair[0] = e[j] + bias;
                        pair[1] = f[j] + bias;
                    }
                    if wt.relu {
                        row.iter_mut().for_each(|v| *v = v.max(0.0));
                    }
                    put(co, s, y, &row[..count]);
                }
            }
        }
    }
}

/// For each of the `P` transformed positions, `[cout x cin] x [cin x t]`: the transformed weights
/// times the band's `t` transformed input tiles `v`, into `m`.
fn products(isa: Isa, wt: &Wino3, v: &[f32], m: &mut [f32], t: usize) {
    let (cin, cout) = (wt.cin, wt.cout);
    for p in 0..P {
        let mut g = Gemm {
            u: &wt.u[p * cin * cout..(p + 1) * cin * cout],
            v: &v[p * cin * t..(p + 1) * cin * t],
            m: &mut m[p * cout * t..(p + 1) * cout * t],
            cin,
            cout,
            tiles: t,
        };
        gemm(isa, &mut g);
    }
}

/// [`input_transform`] and [`output_transform`] compiled for `isa`'s vectors (additions only,
/// so every width rounds them alike).
mod levels {
    use super::*;

    #[allow(clippy::too_many_arguments)]
    pub(super) fn input(
        isa: Isa,
        src: &Source<'_>,
        b: Band,
        dims: (usize, usize, usize),
        cin: usize,
        v: &mut [f32],
        kept: &mut [f32],
        scratch: &mut [f32],
    ) {
        with_simd!(isa, input_transform(src, b, dims, cin, v, kept, scratch))
    }

    pub(super) fn output(
        isa: Isa,
        m: &[f32],
        wt: &Wino3,
        b: Band,
        dims: (usize, usize, usize),
        scratch: &mut [f32],
        put: Put<'_>,
    ) {
        with_simd!(isa, output_transform(m, wt, b, dims, scratch, put))
    }
}

#[cfg(test)]
mod speed;
#[cfg(test)]
mod tests;
