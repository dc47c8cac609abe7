//! The visibility-weighted cost volume (spec section 4), accumulated over the sources while
//! warping, whole or slab by slab of hypotheses in either layout a backend reads.

use ndarray::ArrayView3;
use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
use super::avx2;
use super::{check_hyp, sample, taps, Isa, PaddedPixels, WarpMatrix};
use crate::engine::buffers::AlignedVec;
use crate::error::{Error, Result};
use crate::native::conv::SlabLayout;

pub(super) fn cost_block(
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

/// One source of [`accumulate_cost`]: its padded map, warp matrix and per-pixel weights
/// `[H * W][C]` (the reference feature times the pair's normalised visibility).
pub struct CostSource<'a> {
    pub src: &'a PaddedPixels,
    pub m: WarpMatrix,
    pub weights: &'a [f32],
}

pub(super) struct CostJob<'a> {
    pub(super) sources: &'a [CostSource<'a>],
    pub(super) hyp: &'a [f32],
    /// First hypothesis computed and how many.
    pub(super) k0: usize,
    pub(super) nk: usize,
    pub(super) h: usize,
    pub(super) w: usize,
}

#[inline(always)]
pub(super) fn cost_block_impl<const C: usize>(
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

pub(super) fn cost_block_dyn(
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

pub(super) fn accumulate_cost_slices_with(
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
pub(super) fn check_sources(sources: &[CostSource<'_>], c: usize, h: usize, w: usize) -> Result<()> {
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

pub(super) fn accumulate_cost_padded_with(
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
pub(super) fn run_cost_tasks(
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
