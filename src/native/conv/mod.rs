//! Direct convolutions on zero-bordered planes, for the engine's native kernels (the feature
//! network and the first layer of each 3D U-Net). ONNX Runtime pads channels to blocks of 16 and
//! reorders layouts around every small convolution; these kernels read planes in place, compute
//! exactly the channels asked for, and vectorise along a row (16 pixels per AVX-512 register or
//! two AVX2 registers, two to four rows per tile so each broadcast weight feeds as many FMAs;
//! see `tile`). Weights made bf16 ([`ConvWeights::into_bf16`]) run the bf16 tiles of `bf16`
//! instead, on CPUs with AVX512_BF16.

use rayon::prelude::*;

use crate::engine::buffers::Pool;
use crate::error::{Error, Result};
use crate::native::isa::{Isa, Level};
use crate::native::winograd3d::Wino3;

mod bf16;
mod mix;
mod tile;
mod winograd;
use tile::Tile;
pub use winograd::MAX_M as MAX_FAST_ROWS;

use crate::native::isa::Bf16;
#[cfg(test)]
use bf16::{from_bf16, to_bf16};

/// Output pixels per vector.
const LANES: usize = 16;
/// Most output channels one tile accumulates (2 rows x 12 = 24 of the 32 vector registers).
const MAX_GROUP: usize = 12;
/// Most rows per tile (spare rows [`Padded`] keeps below its planes).
const MAX_ROWS: usize = 4;
/// Cache lines of input a tile may touch per pass (about 32 KiB of a 48 KiB L1).
const L1_LINES: usize = 512;

/// Output channel groups and rows per tile for `cout` channels: tiles of `rows x group`
/// accumulators, at most 24, with as many rows as fit (each weight broadcast then feeds `rows`
/// FMAs and each input load `group`).
fn plan(cout: usize) -> (Vec<usize>, usize) {
    let (rows, most) = match cout {
        0..=6 => (4, 6),
        7..=8 => (3, 8),
        _ => (2, MAX_GROUP),
    };
    let n = cout.div_ceil(most);
    ((0..n).map(|i| (cout - i * cout / n) - (cout - (i + 1) * cout / n)).collect(), rows)
}

/// `c` planes of `h x w` with a zero border of `pad` on every side, row stride
/// `round_up(w, 16) + 2 * pad` and spare zero rows, so a tile may read whole vectors and
/// `MAX_ROWS` rows past any valid pixel without leaving the buffer.
#[derive(Debug, Clone)]
pub struct Padded {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub pad: usize,
    pub stride: usize,
    pub rows: usize,
    pub data: Vec<f32>,
}

impl Padded {
    pub fn zeros(c: usize, h: usize, w: usize, pad: usize) -> Self {
        Self::zeros_in(&Pool::default(), c, h, w, pad)
    }

    /// [`Padded::zeros`] with its buffer from `pool` (give it back with [`Padded::recycle`]).
    pub fn zeros_in(pool: &Pool, c: usize, h: usize, w: usize, pad: usize) -> Self {
        let stride = w.div_ceil(LANES) * LANES + 2 * pad;
        let rows = h + 2 * pad + MAX_ROWS - 1;
        Self { c, h, w, pad, stride, rows, data: pool.zeros(c * rows * stride) }
    }

    /// [`Padded::zeros_in`] for a caller that writes every interior value itself: only what lies
    /// outside the interior (borders, spare rows and columns) is zeroed.
    pub fn bordered_in(pool: &Pool, c: usize, h: usize, w: usize, pad: usize) -> Self {
        let stride = w.div_ceil(LANES) * LANES + 2 * pad;
        let rows = h + 2 * pad + MAX_ROWS - 1;
        let mut data = pool.dirty(c * rows * stride);
        data.par_chunks_mut(stride).enumerate().for_each(|(r, line)| {
            let yp = r % rows;
            if yp < pad || yp >= pad + h {
                line.fill(0.0);
            } else {
                line[..pad].fill(0.0);
                line[pad + w..].fill(0.0);
            }
        });
        Self { c, h, w, pad, stride, rows, data }
    }

    /// Return the buffer to `pool`.
    pub fn recycle(self, pool: &Pool) {
        pool.put(self.data);
    }

    /// Elements per plane.
    pub fn plane_len(&self) -> usize {
        self.rows * self.stride
    }

    /// Offset of plane `i`'s padded origin.
    pub fn plane_offset(&self, i: usize) -> usize {
        i * self.plane_len()
    }

    /// The interior row `y` of plane `i`.
    pub fn row(&self, i: usize, y: usize) -> &[f32] {
        let o = self.plane_offset(i) + (y + self.pad) * self.stride + self.pad;
        &self.data[o..o + self.w]
    }

    /// Every plane's interior rows, mutable, as `(plane, y, row)` jobs for a parallel fill.
    pub fn rows_mut(&mut self) -> impl ParallelIterator<Item = (usize, usize, &mut [f32])> {
        let (h, w, pad, stride, rows) = (self.h, self.w, self.pad, self.stride, self.rows);
        self.data.par_chunks_mut(stride).enumerate().filter_map(move |(r, line)| {
            let (plane, yp) = (r / rows, r % rows);
            (yp >= pad && yp < pad + h).then(|| (plane, yp - pad, &mut line[pad..pad + w]))
        })
    }

    /// Planes in order as an input of [`conv`], with taps starting `first_tap` (<= 0) pixels
    /// from the output pixel.
    pub fn input(&self, first_tap: isize) -> Result<ConvInput<'_>> {
        self.input_from(0, first_tap)
    }

    /// [`Padded::input`] for output rows from `y0` on (row 0 of the convolution is row `y0`).
    pub fn input_from(&self, y0: usize, first_tap: isize) -> Result<ConvInput<'_>> {
        let rows = self.rows.saturating_sub(y0);
        let planes = (0..self.c).map(|i| self.plane_offset(i) + y0 * self.stride).collect();
        ConvInput::new(&self.data, planes, (rows, self.stride, self.stride), self.pad, first_tap)
    }
}

/// Layout of a slab of a cost volume for [`crate::native::cost_conv0::conv0_slab`]: `n` hypothesis
/// slices of `c` channels of `h x w`, each slice `[rows][c][wp]` with a zero border of 1 (the
/// geometry of [`Padded`]), so that one row of every channel of a slice is one contiguous run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SlabLayout {
    pub c: usize,
    pub n: usize,
    pub h: usize,
    pub w: usize,
    /// Padded row length of one channel.
    pub wp: usize,
    /// Padded rows per slice.
    pub rows: usize,
}

impl SlabLayout {
    pub fn new(c: usize, n: usize, h: usize, w: usize) -> Self {
        Self { c, n, h, w, wp: w.div_ceil(LANES) * LANES + 2, rows: h + 2 + MAX_ROWS - 1 }
    }

    /// Values of one slice.
    pub fn slice_len(&self) -> usize {
        self.rows * self.c * self.wp
    }

    /// Values of the slab.
    pub fn len(&self) -> usize {
        self.n * self.slice_len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Offset of channel `ch`'s padded origin (border row and column) in slice `j`; its rows are
    /// `c * wp` apart.
    pub fn origin(&self, j: usize, ch: usize) -> usize {
        j * self.slice_len() + ch * self.wp
    }

    /// Offset of pixel `(y, 0)` of channel `ch` in slice `j`.
    pub fn offset(&self, j: usize, ch: usize, y: usize) -> usize {
        j * self.slice_len() + ((y + 1) * self.c + ch) * self.wp + 1
    }

    /// Zeroes what a slab `buf` needs zeroed when slices `..keep` are copied in afterwards and
    /// every interior pixel of slices `written` is written: all else, borders included
    /// (zeroing whole slabs was a pass over a 64 MiB buffer per slab).
    pub fn clear_unwritten(&self, buf: &mut [f32], written: std::ops::Range<usize>, keep: usize) {
        let (c, h, w, wp) = (self.c, self.h, self.w, self.wp);
        buf.par_chunks_mut(c * wp).enumerate().for_each(|(r, line)| {
            let (j, yp) = (r / self.rows, r % self.rows);
            if j < keep {
                return;
            }
            if written.contains(&j) && (1..=h).contains(&yp) {
                for row in line.chunks_exact_mut(wp) {
                    row[0] = 0.0;
                    row[w + 1..].fill(0.0);
                }
            } else {
                line.fill(0.0);
            }
        });
    }
}

/// Input planes of a convolution: offsets of each plane's padded origin in `data`.
pub struct ConvInput<'a> {
    data: &'a [f32],
    planes: Vec<usize>,
    stride: usize,
    /// Columns of a padded row (`stride` unless planes' rows interleave).
    cols: usize,
    /// `pad + first_tap`: where a tap window starts, in padded coordinates.
    origin: usize,
    rows: usize,
}

impl<'a> ConvInput<'a> {
    /// Planes of `rows` padded rows of `cols` values, `stride` apart (zero border `pad`), at
    /// `planes` in `data`; the kernel's taps start `first_tap` pixels from each output pixel
    /// (`-(ks - 1) / 2` for "same" padding).
    pub fn new(
        data: &'a [f32],
        planes: Vec<usize>,
        (rows, cols, stride): (usize, usize, usize),
        pad: usize,
        first_tap: isize,
    ) -> Result<Self> {
        let origin = pad as isize + first_tap;
        if origin < 0 {
            return Err(Error::Model(format!("convolution taps start {first_tap} past a border of {pad}")));
        }
        if rows == 0 || cols > stride || planes.iter().any(|&p| p + (rows - 1) * stride + cols > data.len()) {
            return Err(Error::Model("convolution input plane outside its buffer".into()));
        }
        Ok(Self { data, planes, stride, cols, origin: origin as usize, rows })
    }
}

/// Weights of a convolution with `cin` input planes and `kh x kw` taps, packed per group of
/// output channels (see `plan`) as `[plane][ky][kx][g]`.
#[derive(Debug, Clone)]
pub struct ConvWeights {
    pub cin: usize,
    pub cout: usize,
    /// Taps per column and per row (equal for the square kernels of [`ConvWeights::new`]).
    pub kh: usize,
    pub kw: usize,
    groups: Vec<(usize, usize, Vec<f32>)>,
    rows: usize,
    bias: Vec<f32>,
    /// Clamp outputs at zero as they are stored (a folded batch norm's ReLU).
    pub relu: bool,
    /// The groups' weights as bf16 pairs (see [`ConvWeights::into_bf16`]).
    bf16: Option<Bf16Weights>,
    /// The fast (Winograd) form, if chosen (see [`ConvWeights::use_fast`]).
    fast: Option<Box<winograd::Fast>>,
    /// The 3D Winograd form of a 3x3x3 convolution, if chosen (see [`ConvWeights::use_winograd3d`]).
    wino3: Option<Box<Wino3>>,
}

/// The bf16 form of a convolution's weights: per group `[pair of planes][ky][kx][g]`, or `None`
/// for a group that stays fp32.
#[derive(Debug, Clone)]
struct Bf16Weights {
    groups: Vec<Option<Vec<u32>>>,
    /// The CPU's AVX512_BF16, for the vector tiles (`None`: the portable bf16 tile, for checks).
    cpu: Option<Bf16>,
}

impl ConvWeights {
    /// From `[cout][cin][ks][ks]` weights (a Conv3d's `[cout][C][kd][kh][kw]` is `cin = C * kd`
    /// planes of `kh x kw`) and an optional bias.
    pub fn new(weight: &[f32], cout: usize, cin: usize, ks: usize, bias: Option<&[f32]>) -> Result<Self> {
        Self::rect(weight, cout, cin, (ks, ks), bias)
    }

    /// [`ConvWeights::new`] for a `kh x kw` kernel, weights `[cout][cin][kh][kw]`.
    pub fn rect(
        weight: &[f32],
        cout: usize,
        cin: usize,
        (kh, kw): (usize, usize),
        bias: Option<&[f32]>,
    ) -> Result<Self> {
        let taps = kh * kw;
        if weight.len() != cout * cin * taps
            || bias.is_some_and(|b| b.len() != cout)
            || cout == 0
            || taps == 0
        {
            return Err(Error::Model(format!(
                "convolution weights of {} values (bias {:?}) do not fit {cout}x{cin}x{kh}x{kw}",
                weight.len(),
                bias.map(<[f32]>::len)
            )));
        }
        let (sizes, rows) = plan(cout);
        let mut groups = Vec::with_capacity(sizes.len());
        let mut o0 = 0;
        for g in sizes {
            let mut packed = Vec::with_capacity(cin * taps * g);
            for i in 0..cin {
                for t in 0..taps {
                    for o in o0..o0 + g {
                        packed.push(weight[(o * cin + i) * taps + t]);
                    }
                }
            }
            groups.push((o0, g, packed));
            o0 += g;
        }
        let bias = bias.map_or_else(|| vec![0.0; cout], <[f32]>::to_vec);
        Ok(Self { cin, cout, kh, kw, groups, rows, bias, relu: false, bf16: None, fast: None, wino3: None })
    }

    /// The same convolution in bf16 (weights and inputs rounded to bf16, fp32 accumulation): it
    /// then runs the AVX512_BF16 tiles at whatever `isa` [`conv`] is given. Kernels wider than
    /// 16 taps keep fp32.
    pub fn into_bf16(mut self, cpu: Bf16) -> Self {
        self.set_bf16(Some(cpu), 0);
        self
    }

    /// [`ConvWeights::into_bf16`] in place, but the first `fp32` output channels stay fp32 (in
    /// groups of their own, computed as the fp32 tiles at AVX-512 compute them).
    pub fn use_bf16(&mut self, cpu: Bf16, fp32: usize) {
        self.set_bf16(Some(cpu), fp32);
    }

    /// [`ConvWeights::use_bf16`] on the portable bf16 tile (any CPU; for checks).
    #[cfg(test)]
    pub(crate) fn into_bf16_portable(mut self, fp32: usize) -> Self {
        self.set_bf16(None, fp32);
        self
    }

    fn set_bf16(&mut self, cpu: Option<Bf16>, fp32: usize) {
        if self.kw > bf16::MAX_KW {
            return;
        }
        let fp32 = fp32.min(self.cout);
        if fp32 > 0 && !self.groups.iter().any(|(o0, _, _)| *o0 == fp32) {
            self.regroup(fp32);
        }
        let (cin, taps) = (self.cin, self.kh * self.kw);
        let groups = self
            .groups
            .iter()
            .map(|(o0, g, packed)| (*o0 >= fp32).then(|| bf16::pack_pairs(packed, cin, taps, *g)))
            .collect();
        self.bf16 = Some(Bf16Weights { groups, cpu });
    }

    /// Groups that split at output channel `at`: each side in groups of at most the plan's
    /// size for its rows.
    fn regroup(&mut self, at: usize) {
        let most = match self.rows {
            4 => 6,
            3 => 8,
            _ => MAX_GROUP,
        };
        let (cin, taps) = (self.cin, self.kh * self.kw);
        let weight = |o: usize, i: usize, t: usize| {
            let (o0, g, packed) =
                self.groups.iter().find(|(o0, g, _)| (*o0..o0 + g).contains(&o)).expect("channel");
            packed[(i * taps + t) * g + o - o0]
        };
        let mut groups = Vec::new();
        for (lo, hi) in [(0, at), (at, self.cout)] {
            let n = (hi - lo).div_ceil(most);
            let mut o0 = lo;
            for k in 0..n {
                let g = (hi - lo) * (k + 1) / n - (hi - lo) * k / n;
                let mut packed = Vec::with_capacity(cin * taps * g);
                for i in 0..cin {
                    for t in 0..taps {
                        packed.extend((o0..o0 + g).map(|o| weight(o, i, t)));
                    }
                }
                groups.push((o0, g, packed));
                o0 += g;
            }
        }
        self.groups = groups;
    }

    /// Runs this convolution as Winograd's F(m, kh) down its columns (`m` output rows per
    /// tile; see `winograd`), or directly again with `m = 0`. An error for a kernel or `m` the
    /// transforms do not cover; bf16 weights keep running in bf16.
    pub fn use_fast(&mut self, m: usize) -> Result<()> {
        self.fast = match m {
            0 => None,
            _ => Some(Box::new(winograd::Fast::new(
                &self.unpacked(),
                self.cout,
                self.cin,
                (self.kh, self.kw),
                m,
            )?)),
        };
        Ok(())
    }

    /// Runs this convolution, a 3x3x3 one over planes `(channel, depth tap)` (as
    /// [`ConvWeights::new`] takes a Conv3d), as Winograd F(2x2x2, 3x3x3) where its caller has a
    /// volume to give ([`crate::native::winograd3d`]), or not (`on = false`). An error for
    /// another kernel. The ReLU is taken as it is when this is called.
    pub fn use_winograd3d(&mut self, on: bool) -> Result<()> {
        if !on {
            self.wino3 = None;
            return Ok(());
        }
        if (self.kh, self.kw) != (3, 3) || !self.cin.is_multiple_of(3) {
            return Err(Error::Model(format!(
                "3D Winograd needs a 3x3x3 kernel, not {} planes of {}x{}",
                self.cin, self.kh, self.kw
            )));
        }
        let w = Wino3::new(&self.unpacked(), self.cout, self.cin / 3, &self.bias, self.relu)?;
        self.wino3 = Some(Box::new(w));
        Ok(())
    }

    /// The 3D Winograd form, where chosen and the weights are not bf16.
    pub(crate) fn winograd3d(&self) -> Option<&Wino3> {
        self.wino3.as_deref().filter(|_| self.bf16.is_none())
    }

    /// Output rows per tile of the fast form (0: direct).
    pub fn fast_rows(&self) -> usize {
        self.fast.as_ref().map_or(0, |f| f.tf.m)
    }

    /// The weights as `[cout][cin][kh][kw]` again.
    fn unpacked(&self) -> Vec<f32> {
        let taps = self.kh * self.kw;
        let mut w = vec![0f32; self.cout * self.cin * taps];
        for (o0, g, packed) in &self.groups {
            for i in 0..self.cin {
                for t in 0..taps {
                    for o in 0..*g {
                        w[((o0 + o) * self.cin + i) * taps + t] = packed[(i * taps + t) * g + o];
                    }
                }
            }
        }
        w
    }

    /// Whether this convolution runs in bf16.
    pub fn is_bf16(&self) -> bool {
        self.bf16.is_some()
    }

    /// The same, with outputs clamped at zero.
    pub fn with_relu(mut self) -> Self {
        self.relu = true;
        self
    }

    /// Output rows one tile computes: a band of rows a multiple of this wastes no work.
    pub fn tile_rows(&self) -> usize {
        self.rows
    }
}

/// Where [`conv`] writes: output channel `o`'s pixel `(y, x)` at `planes[o] + y * stride + x`.
pub struct ConvOutput<'a> {
    pub data: &'a mut [f32],
    pub planes: Vec<usize>,
    pub stride: usize,
}

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: tiles write disjoint pixels (checked in `conv`); the pointer is only offset per tile.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

/// `out[o](y, x) = bias[o] + sum_{i, ky, kx} w[o][i][ky][kx] * in[i](y + ky + first_tap, x + kx + first_tap)`
/// for `y < h`, `x < w`.
pub fn conv(
    isa: Isa,
    input: &ConvInput<'_>,
    weights: &ConvWeights,
    h: usize,
    w: usize,
    out: ConvOutput<'_>,
) -> Result<()> {
    conv_with(isa, input, weights, h, w, out, true)
}

/// [`conv`] on the calling thread alone (for callers that parallelise over bands of rows).
pub fn conv_serial(
    isa: Isa,
    input: &ConvInput<'_>,
    weights: &ConvWeights,
    h: usize,
    w: usize,
    out: ConvOutput<'_>,
) -> Result<()> {
    conv_with(isa, input, weights, h, w, out, false)
}

/// [`conv`] with the tiles of `isa`, over row tiles in parallel or not.
fn conv_with(
    isa: Isa,
    input: &ConvInput<'_>,
    weights: &ConvWeights,
    h: usize,
    w: usize,
    out: ConvOutput<'_>,
    parallel: bool,
) -> Result<()> {
    let bf16 = weights.bf16.as_ref();
    // Beside bf16 groups, fp32 groups run the AVX-512 tiles (the bf16 proof implies AVX-512).
    let level = match bf16 {
        Some(Bf16Weights { cpu: Some(_), .. }) => Level::Avx512,
        Some(_) => Level::Portable,
        None => isa.level(),
    };
    if input.planes.len() != weights.cin || out.planes.len() != weights.cout {
        return Err(Error::Model(format!(
            "convolution of {} -> {} channels given {} input and {} output planes",
            weights.cin,
            weights.cout,
            input.planes.len(),
            out.planes.len()
        )));
    }
    // Every tap of every (possibly phantom, last) row and whole vector stays inside the planes.
    let rows = if level == Level::Avx2 { tile::AVX2_ROWS } else { weights.rows };
    let need_rows = h.div_ceil(rows) * rows + weights.kh - 1 + input.origin;
    let need_cols = w.div_ceil(LANES) * LANES + weights.kw - 1 + input.origin;
    if need_rows > input.rows || need_cols > input.cols {
        return Err(Error::Model(format!(
            "convolution input of {} rows x {} columns is too small for {h}x{w} with {}x{} taps",
            input.rows, input.cols, weights.kh, weights.kw
        )));
    }
    // Output planes must hold their pixels and not overlap (rows of planes may interleave).
    let span = if h == 0 || w == 0 { 0 } else { (h - 1) * out.stride + w };
    let mut sorted = out.planes.clone();
    sorted.sort_unstable();
    let disjoint = |p: usize, q: usize| {
        let delta = q - p;
        let r = delta % out.stride;
        delta >= span || (delta > 0 && r >= w && out.stride - r >= w)
    };
    let overlap = (0..sorted.len()).any(|i| (i + 1..sorted.len()).any(|j| !disjoint(sorted[i], sorted[j])));
    if w > out.stride || overlap || sorted.last().is_some_and(|&p| p + span > out.data.len()) {
        return Err(Error::Model("convolution output planes overlap or leave their buffer".into()));
    }
    if h == 0 || w == 0 {
        return Ok(());
    }
    if let (Some(fast), None) = (&weights.fast, bf16) {
        return winograd::conv(isa, input, weights, fast, h, w, out, parallel);
    }
    let ptr = SendPtr(out.data.as_mut_ptr());
    let oplanes = &out.planes;
    let ostride = out.stride;
    // Many input planes are taken in chunks, each over the whole row of tiles, so that the
    // rows one tile reads (two cache lines per plane and row) stay within L1.
    let taps = weights.kh * weights.kw;
    let chunk = (L1_LINES / (2 * (rows + weights.kh - 1))).max(1);
    // bf16 tiles take planes in pairs: chunks of whole pairs.
    let chunk = if bf16.is_some() { (chunk & !1).max(2) } else { chunk };
    let tile_row = |t: usize| {
        let y = rows * t;
        let valid = (h - y).min(rows);
        let p = ptr;
        for (ci, planes) in input.planes.chunks(chunk).enumerate() {
            let last = (ci + 1) * chunk >= input.planes.len();
            for (gi, (o0, g, packed)) in weights.groups.iter().enumerate() {
                let wlen = taps * g;
                if let Some((bw, Some(pairs))) = bf16.map(|bw| (bw, &bw.groups[gi])) {
                    let pairs = &pairs[ci * chunk / 2 * wlen..(ci * chunk + planes.len()).div_ceil(2) * wlen];
                    let job = Tile {
                        input,
                        planes,
                        kh: weights.kh,
                        kw: weights.kw,
                        weights: pairs,
                        bias: &weights.bias[*o0..*o0 + *g],
                        first: ci == 0,
                        relu: weights.relu && last,
                        y,
                        rows,
                        valid,
                        out: p.0,
                        oplanes: &oplanes[*o0..*o0 + *g],
                        ostride,
                    };
                    for x0 in (0..w).step_by(LANES) {
                        let n = (w - x0).min(LANES);
                        // SAFETY: as below; the vector tiles run only with the CPU's AVX512_BF16
                        // proof, and `kw <= MAX_KW` (`with_bf16`).
                        unsafe {
                            match bw.cpu {
                                #[cfg(target_arch = "x86_64")]
                                Some(_) => bf16::simd::avx512bf16(&job, x0, n),
                                _ => job.scalar(x0, n),
                            }
                        }
                    }
                    continue;
                }
                let job = Tile {
                    input,
                    planes,
                    kh: weights.kh,
                    kw: weights.kw,
                    weights: &packed[ci * chunk * wlen..(ci * chunk + planes.len()) * wlen],
                    bias: &weights.bias[*o0..*o0 + *g],
                    first: ci == 0,
                    relu: weights.relu && last,
                    y,
                    rows,
                    valid,
                    out: p.0,
                    oplanes: &oplanes[*o0..*o0 + *g],
                    ostride,
                };
                for x0 in (0..w).step_by(LANES) {
                    let n = (w - x0).min(LANES);
                    // SAFETY: bounds checked above; tiles of distinct (y, x0) write distinct pixels;
                    // `isa` is a level this CPU has.
                    unsafe {
                        match level {
                            #[cfg(target_arch = "x86_64")]
                            Level::Avx512 => tile::simd::avx512(&job, x0, n),
                            #[cfg(target_arch = "x86_64")]
                            Level::Avx2 => tile::simd::avx2(&job, x0, n),
                            _ => job.scalar(x0, n),
                        }
                    }
                }
            }
        }
    };
    if parallel {
        (0..h.div_ceil(rows)).into_par_iter().for_each(tile_row);
    } else {
        (0..h.div_ceil(rows)).for_each(tile_row);
    }
    Ok(())
}

#[cfg(test)]
mod speed;
#[cfg(test)]
mod tests;
