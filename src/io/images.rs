//! Image loading and the resampling the network inputs need: OpenCV-style bilinear resize,
//! nearest 2x downsampling, zero padding, and the choice of the network input size.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use ndarray::{Array3, Axis};
use rayon::prelude::*;

use crate::error::{Error, Result};

fn img_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Image { path: path.to_path_buf(), msg: format!("{e}; is it a readable JPEG, PNG or TIFF?") }
}

/// Largest image, in pixels, the decoders accept unless [`set_max_image_pixels`] says otherwise:
/// 100 megapixels (a 12000x8000 photograph). A header claiming more is refused before decoding.
pub const DEFAULT_MAX_IMAGE_PIXELS: u64 = 100_000_000;

static MAX_IMAGE_PIXELS: AtomicU64 = AtomicU64::new(DEFAULT_MAX_IMAGE_PIXELS);

/// Sets the pixel limit of every image decoder of the process (`--max-image-pixels`); 0 removes it.
pub fn set_max_image_pixels(pixels: u64) {
    MAX_IMAGE_PIXELS.store(if pixels == 0 { u64::MAX } else { pixels }, Ordering::Relaxed);
}

/// The pixel limit in force (see [`set_max_image_pixels`]).
pub fn max_image_pixels() -> u64 {
    MAX_IMAGE_PIXELS.load(Ordering::Relaxed)
}

/// Refuses an image whose header claims more than [`max_image_pixels`] (a decompression bomb, or
/// garbage that would be decoded into gigabytes).
pub fn check_image_pixels(path: &Path, width: u64, height: u64) -> Result<()> {
    check_pixels(path, width, height, &format!("the header says {width}x{height} pixels"))
}

/// [`check_image_pixels`] for an image undistorted to `undistorted` (width, height) from a file
/// whose header says `header`: the message names both sizes.
pub fn check_undistorted_pixels(path: &Path, header: (u32, u32), undistorted: (u32, u32)) -> Result<()> {
    let (w, h) = (u64::from(undistorted.0), u64::from(undistorted.1));
    let what = format!(
        "the header says {}x{} pixels, undistorted to {w}x{h} pixels (the undistorted view's size)",
        header.0, header.1
    );
    check_pixels(path, w, h, &what)
}

fn check_pixels(path: &Path, width: u64, height: u64, what: &str) -> Result<()> {
    let limit = max_image_pixels();
    let pixels = width.saturating_mul(height);
    if pixels > limit {
        return Err(Error::Image {
            path: path.to_path_buf(),
            msg: format!(
                "{what} ({:.1} MP), above the limit of {:.1} MP; if the image is real, raise the limit with \
                 --max-image-pixels {pixels}",
                pixels as f64 / 1e6,
                limit as f64 / 1e6
            ),
        });
    }
    Ok(())
}

fn reader(path: &Path) -> Result<image::ImageReader<std::io::BufReader<std::fs::File>>> {
    let mut reader = image::ImageReader::open(path)
        .map_err(|e| Error::io(path, e))?
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?;
    // The pixel count is checked from the header; the allocation limit follows it (RGBA, 16 bits).
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(max_image_pixels().saturating_mul(8).max(512 << 20));
    reader.limits(limits);
    Ok(reader)
}

pub(crate) fn open_image(path: &Path) -> Result<image::DynamicImage> {
    use image::ImageDecoder;
    let decoder = reader(path)?.into_decoder().map_err(|e| img_err(path, e))?;
    let (w, h) = decoder.dimensions();
    check_image_pixels(path, u64::from(w), u64::from(h))?;
    // The decoded pixels and the 8-bit RGB copy made of them.
    let rgb = u64::from(w) * u64::from(h) * 3;
    reserve_for(path, decoder.total_bytes().saturating_add(rgb).saturating_add(rgb))?;
    image::DynamicImage::from_decoder(decoder).map_err(|e| img_err(path, e))
}

/// Asks the system for `bytes` and gives them back at once, without touching a page, before an
/// image of that much memory is decoded: Rust's allocations abort the process when refused (an
/// embedding interpreter near its limit), this fails with [`Error::OutOfMemory`] instead. Memory
/// taken by others between this call and the decoding is not covered.
pub fn reserve_for(path: &Path, bytes: u64) -> Result<()> {
    crate::limits::reserve(bytes, &format!("decoding {}", path.display()))
}

fn is_jpeg(path: &Path) -> bool {
    let mut magic = [0u8; 3];
    std::fs::File::open(path).and_then(|mut f| std::io::Read::read_exact(&mut f, &mut magic)).is_ok()
        && magic == [0xFF, 0xD8, 0xFF]
}

/// JPEG through libjpeg-turbo's decoder (as bundled by mozjpeg): the decoder OpenCV and PIL use,
/// so our pixels equal the reference pipeline's bit for bit (zune-jpeg differs by up to 4 levels).
fn decode_jpeg(path: &Path) -> Result<Array3<u8>> {
    let bytes = crate::limits::read_file(path)?;
    // libjpeg fills a truncated file with grey and only warns; a missing end marker is an error here.
    let tail = &bytes[bytes.len().saturating_sub(4096)..];
    if !tail.windows(2).any(|w| w == [0xFF, 0xD9]) {
        return Err(img_err(path, "truncated JPEG (no end-of-image marker)"));
    }
    let decoded = std::panic::catch_unwind(|| -> Result<(usize, usize, Vec<u8>)> {
        let d = mozjpeg::Decompress::new_mem(&bytes).map_err(|e| img_err(path, e))?;
        // The header is read: refuse a bomb before libjpeg allocates its pixels.
        check_image_pixels(path, d.width() as u64, d.height() as u64)?;
        // The scanlines and the flat copy of them.
        reserve_for(path, d.width() as u64 * d.height() as u64 * 6)?;
        let mut img = d.rgb().map_err(|e| img_err(path, e))?;
        let (w, h) = (img.width(), img.height());
        let px: Vec<[u8; 3]> = img.read_scanlines().map_err(|e| img_err(path, e))?;
        img.finish().map_err(|e| img_err(path, e))?;
        Ok((w, h, px.into_iter().flatten().collect()))
    });
    match decoded {
        Ok(Ok((w, h, raw))) => Array3::from_shape_vec((h, w, 3), raw).map_err(|e| img_err(path, e)),
        Ok(Err(e)) => Err(e),
        Err(_) => Err(img_err(path, "corrupt JPEG data")),
    }
}

/// Width and height from the image header, without decoding the pixels.
/// The size is checked against [`max_image_pixels`], so a scene with a bomb is refused when it
/// is opened.
pub fn image_size(path: &Path) -> Result<(u32, u32)> {
    let (w, h) = reader(path)?.into_dimensions().map_err(|e| img_err(path, e))?;
    check_image_pixels(path, u64::from(w), u64::from(h))?;
    Ok((w, h))
}

/// Loads an image as 8-bit RGB `[H, W, 3]`. Grey is replicated, alpha dropped; 16-bit and float
/// images are converted to 8 bits (16-bit: `round(v / 257)`) with a warning.
pub fn load_rgb8(path: &Path) -> Result<Array3<u8>> {
    use image::DynamicImage as D;
    if is_jpeg(path) {
        return decode_jpeg(path);
    }
    let img = open_image(path)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let raw: Vec<u8> = match img {
        D::ImageLuma8(_) | D::ImageLumaA8(_) | D::ImageRgb8(_) | D::ImageRgba8(_) => {
            img.into_rgb8().into_raw()
        }
        D::ImageLuma16(_) | D::ImageLumaA16(_) | D::ImageRgb16(_) | D::ImageRgba16(_) => {
            tracing::warn!("{}: 16-bit image converted to 8 bits (v / 257, rounded)", path.display());
            img.into_rgb16().into_raw().into_iter().map(|v| ((u32::from(v) + 128) / 257) as u8).collect()
        }
        other => {
            tracing::warn!("{}: {:?} image converted to 8-bit RGB", path.display(), other.color());
            other.into_rgb8().into_raw()
        }
    };
    Array3::from_shape_vec((h, w, 3), raw).map_err(|e| img_err(path, e))
}

/// Loads an image as float RGB `[3, H, W]` with values `v / 255` (see [`load_rgb8`]).
pub fn load_rgb(path: &Path) -> Result<Array3<f32>> {
    rgb8_to_chw(&load_rgb8(path)?)
}

/// `[H, W, 3]` bytes to `[3, H, W]` floats `v / 255`; [`crate::Error::OutOfMemory`] when the
/// system refuses the floats.
pub fn rgb8_to_chw(img: &Array3<u8>) -> Result<Array3<f32>> {
    let (h, w, c) = img.dim();
    let mut out = float_image((c, h, w), "converting")?;
    for k in 0..c {
        let src = img.index_axis(Axis(2), k);
        out.index_axis_mut(Axis(0), k).zip_mut_with(&src, |o, &v| *o = f32::from(v) / 255.0);
    }
    Ok(out)
}

/// A zeroed float image `[c, h, w]` for `doing` (resizing, padding), allocated fallibly.
fn float_image((c, h, w): (usize, usize, usize), doing: &str) -> Result<Array3<f32>> {
    crate::limits::try_array(ndarray::Ix3(c, h, w), 0.0f32, || {
        format!("{doing} an image to {w}x{h} ({c} float channels)")
    })
}

/// Bilinear resize of `[C, H, W]` to `[C, out_h, out_w]` with OpenCV `INTER_LINEAR` semantics on
/// float images: half-pixel centres (`src = (dst + 0.5) * in / out - 0.5`), no antialiasing,
/// coordinates clamped to the first and last pixel. Horizontal pass first, then vertical, like OpenCV.
/// [`crate::Error::OutOfMemory`] when the system refuses the output.
pub fn resize_bilinear(img: &Array3<f32>, out_h: usize, out_w: usize) -> Result<Array3<f32>> {
    let (c, h, w) = img.dim();
    let src = img.as_standard_layout();
    let src = src.as_slice().unwrap_or(&[]);
    resize_rows(
        (c, h, w),
        (out_h, out_w),
        1,
        |k, y| &src[(k * h + y) * w..(k * h + y + 1) * w],
        |v: &[f32]| v[0],
    )
}

/// [`resize_bilinear`] of [`rgb8_to_chw`]`(img)`, bit for bit, without the full-size float copy.
pub fn resize_rgb8(img: &Array3<u8>, out_h: usize, out_w: usize) -> Result<Array3<f32>> {
    let (h, w, c) = img.dim();
    if (h, w) == (out_h, out_w) {
        return rgb8_to_chw(img);
    }
    if c != 3 {
        return resize_bilinear(&rgb8_to_chw(img)?, out_h, out_w);
    }
    let lut: Vec<f32> = (0..=255u8).map(|v| f32::from(v) / 255.0).collect();
    let src = img.as_standard_layout();
    let src = src.as_slice().unwrap_or(&[]);
    // Channel k of a row is every third byte from k on.
    resize_rows(
        (3, h, w),
        (out_h, out_w),
        3,
        |k, y| &src[y * w * 3 + k..(y + 1) * w * 3],
        |v: &[u8]| lut[v[0] as usize],
    )
}

/// The resize over rows given by `row(channel, y)`, reading pixel `x` of a row with
/// `px(&row[x * step..])` (`step` 1 for planes, 3 for interleaved RGB).
fn resize_rows<'a, T: Sync + 'a>(
    (c, h, w): (usize, usize, usize),
    (out_h, out_w): (usize, usize),
    step: usize,
    row: impl Fn(usize, usize) -> &'a [T] + Sync,
    px: impl Fn(&[T]) -> f32 + Sync,
) -> Result<Array3<f32>> {
    let mut out = float_image((c, out_h, out_w), "resizing")?;
    if c == 0 || h == 0 || w == 0 || out_h == 0 || out_w == 0 {
        return Ok(out);
    }
    let xt = cv_taps(w, out_w);
    let yt = cv_taps(h, out_h);
    let out_slice = out.as_slice_mut().unwrap_or(&mut []);
    out_slice.par_chunks_mut(out_w).enumerate().for_each(|(r, orow)| {
        let (k, y) = (r / out_h, r % out_h);
        let (y0, y1, b1) = yt[y];
        let b0 = 1.0 - b1;
        let (s0, s1) = (row(k, y0), row(k, y1));
        for (o, &(x0, x1, a1)) in orow.iter_mut().zip(xt.iter()) {
            let a0 = 1.0 - a1;
            let h0 = px(&s0[x0 * step..]) * a0 + px(&s0[x1 * step..]) * a1;
            let h1 = px(&s1[x0 * step..]) * a0 + px(&s1[x1 * step..]) * a1;
            *o = h0 * b0 + h1 * b1;
        }
    });
    Ok(out)
}

/// OpenCV's linear taps: (left index, right index, weight of the right one).
fn cv_taps(n_in: usize, n_out: usize) -> Vec<(usize, usize, f32)> {
    // OpenCV derives the scale as 1 / (out / in) in double.
    let scale = 1.0 / (n_out as f64 / n_in as f64);
    (0..n_out)
        .map(|d| {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let s = f.floor();
            let mut a = f - s;
            let mut i = s as i64;
            if i < 0 {
                i = 0;
                a = 0.0;
            }
            if i >= n_in as i64 - 1 {
                i = n_in as i64 - 1;
                a = 0.0;
            }
            let i = i as usize;
            (i, (i + 1).min(n_in - 1), a)
        })
        .collect()
}

/// Nearest 2x downsampling `[C, H, W]` to `[C, H/2, W/2]`: output pixel `(i, j)` is input `(2i, 2j)`.
/// The copy is allocated fallibly ([`Error::OutOfMemory`] naming it); [`nearest_half`] is the
/// same without a copy.
pub fn downsample_nearest2(img: &Array3<f32>) -> Result<Array3<f32>> {
    let half = nearest_half(img);
    let (c, h, w) = half.dim();
    crate::limits::try_copy(half, || format!("halving an image to {w}x{h} ({c} float channels)"))
}

/// [`downsample_nearest2`] as a view into `img` (no copy).
pub fn nearest_half(img: &Array3<f32>) -> ndarray::ArrayView3<'_, f32> {
    let (_, h, w) = img.dim();
    img.slice(ndarray::s![.., ..h / 2 * 2;2, ..w / 2 * 2;2])
}

/// Zero-pads `[C, H, W]` at the bottom and right up to multiples of `m` (intrinsics unchanged).
pub fn pad_to_multiple(img: &Array3<f32>, m: usize) -> Result<Array3<f32>> {
    let m = m.max(1);
    let (c, h, w) = img.dim();
    let (ph, pw) = (h.div_ceil(m) * m, w.div_ceil(m) * m);
    let mut out = float_image((c, ph, pw), "padding")?;
    out.slice_mut(ndarray::s![.., ..h, ..w]).assign(img);
    Ok(out)
}

/// The network input size for an image and the factors its intrinsics are scaled by.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NetworkSize {
    /// Network input width, a multiple of 64.
    pub width: u32,
    /// Network input height, a multiple of 64.
    pub height: u32,
    /// `width / w0`: factor for row 0 of K.
    pub scale_x: f64,
    /// `height / h0`: factor for row 1 of K.
    pub scale_y: f64,
}

/// Chooses the network input size for an image of `w x h`. With `exact = Some((width, height))`
/// that size is used (both must be multiples of 64). Otherwise the image is scaled down (never up)
/// so its long side is at most `max_size`, and each side is rounded down to a multiple of 64 (at
/// least 64). The aspect ratio may change slightly; `scale_x`/`scale_y` account for it.
pub fn network_size(w: u32, h: u32, max_size: Option<u32>, exact: Option<(u32, u32)>) -> Result<NetworkSize> {
    if w == 0 || h == 0 {
        return Err(Error::InvalidOption {
            name: "image size",
            value: format!("{w}x{h}"),
            msg: "the image is empty".into(),
        });
    }
    let (nw, nh) = match exact {
        Some((ew, eh)) => {
            if ew == 0 || eh == 0 || ew % 64 != 0 || eh % 64 != 0 {
                return Err(Error::InvalidOption {
                    name: "network size",
                    value: format!("{ew}x{eh}"),
                    msg: "width and height must be positive multiples of 64 (e.g. 1536x1152)".into(),
                });
            }
            (ew, eh)
        }
        None => {
            let s = match max_size {
                Some(0) => {
                    return Err(Error::InvalidOption {
                        name: "max size",
                        value: "0".into(),
                        msg: "must be at least 64".into(),
                    })
                }
                Some(m) => (f64::from(m) / f64::from(w.max(h))).min(1.0),
                None => 1.0,
            };
            // The epsilon keeps exact products (e.g. 0.5 * 1600) from rounding down by one.
            let round64 = |v: u32| ((((f64::from(v) * s) + 1e-6).floor() as u32) / 64 * 64).max(64);
            (round64(w), round64(h))
        }
    };
    Ok(NetworkSize {
        width: nw,
        height: nh,
        scale_x: f64::from(nw) / f64::from(w),
        scale_y: f64::from(nh) / f64::from(h),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn network_sizes() {
        let s = network_size(1600, 1200, None, None).unwrap();
        assert_eq!((s.width, s.height), (1600, 1152));
        assert!((s.scale_y - 0.96).abs() < 1e-12);
        let s = network_size(1600, 1200, Some(800), None).unwrap();
        assert_eq!((s.width, s.height), (768, 576));
        let s = network_size(1600, 1200, None, Some((1536, 1152))).unwrap();
        assert_eq!((s.scale_x, s.scale_y), (0.96, 0.96));
        assert!(network_size(1600, 1200, None, Some((1530, 1152))).is_err());
        let s = network_size(40, 30, Some(2000), None).unwrap();
        assert_eq!((s.width, s.height), (64, 64));
    }

    #[test]
    fn resize_identity_and_2x() {
        let img = Array3::from_shape_fn((2, 4, 6), |(c, y, x)| (c * 100 + y * 10 + x) as f32);
        assert_eq!(resize_bilinear(&img, 4, 6).unwrap(), img);
        let half = resize_bilinear(&img, 2, 3).unwrap();
        // A 2x downscale averages 2x2 blocks.
        assert_eq!(half[[1, 1, 2]], 129.5);
        let up = resize_bilinear(&img, 8, 12).unwrap();
        assert_eq!(up[[0, 0, 0]], 0.0);
        assert_eq!(up[[0, 7, 11]], 35.0);
    }

    #[test]
    fn resize_of_bytes_equals_resize_of_floats() {
        let img = Array3::from_shape_fn((7, 9, 3), |(y, x, c)| ((y * 37 + x * 11 + c * 71) % 256) as u8);
        for (oh, ow) in [(7, 9), (3, 4), (5, 8), (14, 20), (1, 1)] {
            let want = resize_bilinear(&rgb8_to_chw(&img).unwrap(), oh, ow).unwrap();
            assert_eq!(resize_rgb8(&img, oh, ow).unwrap(), want, "{oh}x{ow}");
        }
    }

    #[test]
    fn nearest_and_pad() {
        let img = Array3::from_shape_fn((1, 4, 4), |(_, y, x)| (y * 4 + x) as f32);
        let d = downsample_nearest2(&img).unwrap();
        assert_eq!(d.as_slice().unwrap(), &[0.0, 2.0, 8.0, 10.0]);
        let p = pad_to_multiple(&img, 3).unwrap();
        assert_eq!(p.dim(), (1, 6, 6));
        assert_eq!(p[[0, 3, 3]], 15.0);
        assert_eq!(p[[0, 5, 5]], 0.0);
        assert_eq!(p[[0, 4, 0]], 0.0);
    }
}
