//! Small PNG pictures of a view's maps, made in memory: depth and confidence through the viridis
//! colour map, photographs and masks scaled down. The viewer's panel and the run report show them.

use ndarray::{Array2, Array3, ArrayView2};

use crate::error::{Error, Result};
use crate::io::depth_maps::viridis;

/// Longest side of a thumbnail.
pub const THUMB_SIDE: usize = 480;

fn valid(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

/// Output size and nearest-neighbour source index for a picture of `h` x `w` scaled to fit `side`.
fn fit(h: usize, w: usize, side: usize) -> (usize, usize) {
    let s = (side as f64 / h.max(w).max(1) as f64).min(1.0);
    (((h as f64 * s).round() as usize).max(1), ((w as f64 * s).round() as usize).max(1))
}

/// Encodes 8-bit RGB pixels (`[H, W, 3]`) as PNG.
pub fn encode_rgb_png(rgb: &Array3<u8>) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    let (h, w, _) = rgb.dim();
    let bytes: Vec<u8> = rgb.iter().copied().collect();
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(&bytes, w as u32, h as u32, image::ExtendedColorType::Rgb8)
        .map_err(|e| Error::Image { path: "<thumbnail>".into(), msg: format!("PNG encoding failed: {e}") })?;
    Ok(out)
}

/// A map (`[H, W]`) scaled by nearest neighbour to fit `side` and coloured by `colour`.
fn picture(map: ArrayView2<f32>, side: usize, colour: impl Fn(f32) -> [u8; 3]) -> Array3<u8> {
    let (h, w) = map.dim();
    let (oh, ow) = fit(h, w, side);
    let mut out = Array3::<u8>::zeros((oh, ow, 3));
    for y in 0..oh {
        let sy = (y * h / oh).min(h.saturating_sub(1));
        for x in 0..ow {
            let sx = (x * w / ow).min(w.saturating_sub(1));
            let c = colour(map[[sy, sx]]);
            for k in 0..3 {
                out[[y, x, k]] = c[k];
            }
        }
    }
    out
}

/// The 2nd and 98th percentiles of the valid depths (the colour map's range).
pub fn depth_range(depth: ArrayView2<f32>) -> Option<(f32, f32)> {
    let mut v: Vec<f32> = depth.iter().copied().filter(|&d| valid(d)).collect();
    if v.is_empty() {
        return None;
    }
    let lo_at = ((v.len() - 1) as f64 * 0.02).round() as usize;
    let hi_at = ((v.len() - 1) as f64 * 0.98).round() as usize;
    let lo = *v.select_nth_unstable_by(lo_at, f32::total_cmp).1;
    let hi = *v.select_nth_unstable_by(hi_at, f32::total_cmp).1;
    Some((lo, hi))
}

/// Depth through viridis over its 2-98 % range (near dark, far bright); no depth is black.
pub fn depth_png(depth: ArrayView2<f32>, side: usize) -> Result<Vec<u8>> {
    let (lo, hi) = depth_range(depth).unwrap_or((0.0, 1.0));
    let span = if hi > lo { hi - lo } else { 1.0 };
    encode_rgb_png(&picture(depth, side, |d| if valid(d) { viridis((d - lo) / span) } else { [0; 3] }))
}

/// Confidence in `[0, 1]` through viridis; not finite is black.
pub fn confidence_png(confidence: ArrayView2<f32>, side: usize) -> Result<Vec<u8>> {
    encode_rgb_png(&picture(confidence, side, |c| if c.is_finite() { viridis(c) } else { [0; 3] }))
}

/// A mask (`[H, W]`, 0 = masked) as black (masked) and white.
pub fn mask_png(mask: &Array2<u8>, side: usize) -> Result<Vec<u8>> {
    let m = mask.mapv(|v| if v == 0 { 0.0f32 } else { 1.0 });
    encode_rgb_png(&picture(m.view(), side, |v| if v > 0.5 { [255; 3] } else { [0; 3] }))
}

/// A photograph (`[H, W, 3]`) scaled by nearest neighbour to fit `side`.
pub fn rgb_png(rgb: &Array3<u8>, side: usize) -> Result<Vec<u8>> {
    let (h, w, _) = rgb.dim();
    let (oh, ow) = fit(h, w, side);
    let out = Array3::from_shape_fn((oh, ow, 3), |(y, x, k)| {
        rgb[[(y * h / oh).min(h.saturating_sub(1)), (x * w / ow).min(w.saturating_sub(1)), k]]
    });
    encode_rgb_png(&out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thumbnails_fit_and_colour() {
        let mut depth = Array2::from_shape_fn((300, 1000), |(_, x)| 1.0 + x as f32);
        depth[[0, 0]] = 0.0;
        let png = depth_png(depth.view(), 480).unwrap();
        let img = image::load_from_memory(&png).unwrap().into_rgb8();
        assert_eq!((img.width(), img.height()), (480, 144));
        assert_eq!(img.get_pixel(0, 0).0, [0, 0, 0], "no depth is black");
        assert_eq!(img.get_pixel(479, 100).0, viridis(1.0), "far is the top of the map");
        let small = confidence_png(Array2::from_elem((4, 4), 1.0f32).view(), 480).unwrap();
        let img = image::load_from_memory(&small).unwrap().into_rgb8();
        assert_eq!((img.width(), img.height()), (4, 4), "never scaled up");
        assert_eq!(depth_range(Array2::<f32>::zeros((2, 2)).view()), None);
    }
}
