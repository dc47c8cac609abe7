//! Spec section 5, the refinement: the backend's residual on bands of rows, then
//! `((up2(n) + res) / 10 * (dmax' - dmin') + dmin') * interval` with the bilinear
//! (align_corners=True) upsampling of the normalised stage-3 depth over the whole image.

use ndarray::{s, Array2, ArrayView3, Axis};
use rayon::prelude::*;

use crate::engine::backend::{Backend, Work};
use crate::error::{Error, Result};

/// Rows of context above and below each band of the refinement (its receptive field reaches
/// 8 rows; even, so the half-resolution depth stays aligned).
pub const REFINE_MARGIN: usize = 16;

/// The refined depth of `image` (`[3, H, W]`) from the stage-3 `depth` (`[H / 2, W / 2]`) and
/// `range` `[min, max, interval]`. The residual runs on bands of at most `band_pixels` (plus
/// [`REFINE_MARGIN`] rows on each side, wider than the residual network's receptive field, so
/// each band's rows are exact).
pub(crate) fn refine(
    backend: &dyn Backend,
    image: ArrayView3<'_, f32>,
    depth: &Array2<f32>,
    range: [f32; 3],
    band_pixels: usize,
    work: Work<'_>,
) -> Result<Array2<f32>> {
    let (_, hh, ww) = image.dim();
    let (h, w) = depth.dim();
    if (2 * h, 2 * w) != (hh, ww) {
        return Err(Error::Shape(format!("stage 3 depth is {h}x{w} for a {hh}x{ww} image")));
    }
    let rows = (band_pixels / ww.max(1)).max(2 * REFINE_MARGIN) / 2 * 2;
    let mut res =
        crate::limits::try_array(ndarray::Ix2(hh, ww), 0.0f32, || format!("the refined depth at {ww}x{hh}"))?;
    for y0 in (0..hh).step_by(rows) {
        let y1 = (y0 + rows).min(hh);
        let (ya, yb) = (y0.saturating_sub(REFINE_MARGIN), (y1 + REFINE_MARGIN).min(hh));
        let img = image.slice(s![.., ya..yb, ..]);
        let img = img.as_standard_layout();
        let dep = depth.slice(s![ya / 2..yb / 2, ..]);
        let dep = dep.as_standard_layout();
        let (im, de) = (img.as_slice().unwrap_or(&[]), dep.as_slice().unwrap_or(&[]));
        let last = work.lean && y1 == hh;
        let band = backend.refine_residual(im, de, (yb - ya, ww), range, work, last)?;
        let band = ndarray::ArrayView2::from_shape((yb - ya, ww), &band)
            .map_err(|e| Error::Shape(format!("refine residual: {e}")))?;
        res.slice_mut(s![y0..y1, ..]).assign(&band.slice(s![y0 - ya..y1 - ya, ..]));
    }
    if work.lean {
        work.pool.clear();
    }
    // n = (depth / iv - dmin') / (dmax' - dmin') * 10 at half resolution, in torch's order.
    let [dmin, dmax, iv] = range;
    let (lo, hi) = (dmin / iv, dmax / iv);
    let n = depth.mapv(|d| (d / iv - lo) / (hi - lo) * 10.0);
    let sy = if hh > 1 { (h - 1) as f32 / (hh - 1) as f32 } else { 0.0 };
    let sx = if ww > 1 { (w - 1) as f32 / (ww - 1) as f32 } else { 0.0 };
    let cols: Vec<(usize, usize, f32)> = (0..ww)
        .map(|x| {
            let fx = x as f32 * sx;
            let x0 = (fx.floor() as usize).min(w - 1);
            (x0, (x0 + 1).min(w - 1), fx - x0 as f32)
        })
        .collect();
    let mut out = res;
    out.axis_iter_mut(Axis(0)).into_par_iter().enumerate().for_each(|(y, mut row)| {
        let fy = y as f32 * sy;
        let y0 = (fy.floor() as usize).min(h - 1);
        let (y1, ly) = ((y0 + 1).min(h - 1), fy - y0 as f32);
        for (v, &(x0, x1, lx)) in row.iter_mut().zip(&cols) {
            let top = n[[y0, x0]] * (1.0 - lx) + n[[y0, x1]] * lx;
            let bot = n[[y1, x0]] * (1.0 - lx) + n[[y1, x1]] * lx;
            let up = top * (1.0 - ly) + bot * ly;
            *v = ((up + *v) / 10.0 * (hi - lo) + lo) * iv;
        }
    });
    Ok(out)
}
