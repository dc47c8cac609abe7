//! Feature maps in the layouts the fused kernels read: pixel-major (`[pixel][C]`), plain or with
//! a one-pixel zero border.

use ndarray::ArrayView3;
use rayon::prelude::*;

use crate::engine::buffers::{AlignedVec, Pool};

/// Feature maps of one image in pixel-major order with a one-pixel zero border:
/// `[(H + 2) * (W + 2)][C]`, ready for [`super::pair_entropy`] and [`super::accumulate_cost`].
#[derive(Debug, Clone)]
pub struct PaddedPixels {
    pub(super) channels: usize,
    pub(super) height: usize,
    pub(super) width: usize,
    pub(super) data: AlignedVec,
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
