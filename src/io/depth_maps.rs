//! Depth-map files: PFM (MVSNet convention) read and write, single-channel EXR, 16-bit and
//! colourised 8-bit depth PNGs and confidence PNGs. Every writer is atomic: it writes a temporary
//! file in the target folder and renames it, so a crash never leaves a half-written output.

use std::io::Write;
use std::path::Path;

use ndarray::{Array2, Array3, ArrayView2};

use crate::error::{Error, Result};

pub use crate::io::atomic::write_atomic;

fn bad(path: &Path, msg: impl Into<String>) -> Error {
    Error::Image { path: path.to_path_buf(), msg: msg.into() }
}

/// Reads a single-channel PFM (`Pf`). Little- and big-endian files are accepted (the sign of the
/// scale says which); rows are stored bottom to top. Returns `[H, W]`.
pub fn read_pfm(path: &Path) -> Result<Array2<f32>> {
    let bytes = crate::limits::read_file(path)?;
    parse_pfm(&bytes, path)
}

/// Parses PFM bytes; `path` is only used in messages.
pub fn parse_pfm(bytes: &[u8], path: &Path) -> Result<Array2<f32>> {
    // Header: four whitespace-separated tokens, then exactly one whitespace byte before the data.
    let mut tokens = Vec::with_capacity(4);
    let mut i = 0usize;
    while tokens.len() < 4 {
        while i < bytes.len() && bytes[i].is_ascii_whitespace() {
            i += 1;
        }
        let start = i;
        while i < bytes.len() && !bytes[i].is_ascii_whitespace() {
            i += 1;
        }
        if start == i || i - start > 32 {
            return Err(bad(path, "not a PFM file: truncated or malformed header"));
        }
        tokens.push(String::from_utf8_lossy(&bytes[start..i]).into_owned());
    }
    if i >= bytes.len() {
        return Err(bad(path, "PFM file has a header but no data"));
    }
    let data_start = i + 1;
    match tokens[0].as_str() {
        "Pf" => {}
        "PF" => {
            return Err(bad(path, "colour PFM (PF); a depth map must be single-channel (Pf)"));
        }
        t => return Err(bad(path, format!("not a PFM file (magic `{t}`, expected `Pf`)"))),
    }
    let parse_dim = |t: &str| t.parse::<usize>().ok().filter(|&v| v > 0 && v < 1 << 20);
    let (Some(w), Some(h)) = (parse_dim(&tokens[1]), parse_dim(&tokens[2])) else {
        return Err(bad(path, format!("bad PFM size `{} {}`", tokens[1], tokens[2])));
    };
    let scale: f32 = tokens[3]
        .parse()
        .ok()
        .filter(|s: &f32| s.is_finite() && *s != 0.0)
        .ok_or_else(|| bad(path, format!("bad PFM scale `{}`", tokens[3])))?;
    let little = scale < 0.0;
    let need = w * h * 4;
    let data = &bytes[data_start..];
    if data.len() < need {
        return Err(bad(
            path,
            format!("PFM data truncated: {w}x{h} needs {need} bytes, the file has {}", data.len()),
        ));
    }
    let mut out = crate::limits::try_array(ndarray::Ix2(h, w), 0.0f32, || {
        format!("reading the depth map {} ({w}x{h})", path.display())
    })?;
    for (row_from_bottom, chunk) in data[..need].chunks_exact(w * 4).enumerate() {
        let y = h - 1 - row_from_bottom;
        for (x, b) in chunk.chunks_exact(4).enumerate() {
            let b = [b[0], b[1], b[2], b[3]];
            out[[y, x]] = if little { f32::from_le_bytes(b) } else { f32::from_be_bytes(b) };
        }
    }
    Ok(out)
}

/// Writes a single-channel little-endian PFM (`Pf`, scale -1, rows bottom to top).
pub fn write_pfm(path: &Path, depth: ArrayView2<f32>) -> Result<()> {
    let (h, w) = depth.dim();
    write_atomic(path, |f| {
        let io = |e| Error::io(path, e);
        write!(f, "Pf\n{w} {h}\n-1\n").map_err(io)?;
        let mut row = Vec::with_capacity(w * 4);
        for y in (0..h).rev() {
            row.clear();
            for x in 0..w {
                row.extend_from_slice(&depth[[y, x]].to_le_bytes());
            }
            f.write_all(&row).map_err(io)?;
        }
        Ok(())
    })
}

/// Name of the channel of a single-channel EXR.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExrChannel {
    /// `Y`: read as greyscale by most viewers.
    Y,
    /// `Z`: the conventional depth channel.
    Z,
}

/// Writes a single-channel 32-bit float EXR (lossless ZIP compression); the same depth gives the
/// same bytes.
pub fn write_exr(path: &Path, depth: ArrayView2<f32>, channel: ExrChannel) -> Result<()> {
    use exr::prelude::*;
    let (h, w) = depth.dim();
    let mut samples = crate::limits::try_with_capacity(depth.len(), || {
        format!("writing {}: a copy of the {w}x{h} depth map", path.display())
    })?;
    samples.extend(depth.iter().copied());
    let name = match channel {
        ExrChannel::Y => "Y",
        ExrChannel::Z => "Z",
    };
    let ch = AnyChannel::new(name, FlatSamples::F32(samples));
    let mut list = SmallVec::new();
    list.push(ch);
    // Blocks in increasing line order: with `Unspecified` the parallel compressor writes them as
    // its threads finish, so the same depth gave different bytes from run to run.
    let encoding = Encoding { line_order: LineOrder::Increasing, ..Encoding::FAST_LOSSLESS };
    let layer = Layer::new((w, h), LayerAttributes::named("depth"), encoding, AnyChannels::sort(list));
    let image = Image::from_layer(layer);
    write_atomic(path, |f| {
        image
            .write()
            .to_buffered(f)
            .map_err(|e| crate::error::Error::Output { path: path.to_path_buf(), msg: e.to_string() })
    })
}

fn write_png(path: &Path, bytes: &[u8], w: usize, h: usize, color: image::ExtendedColorType) -> Result<()> {
    use image::ImageEncoder;
    let (w32, h32) = (
        u32::try_from(w).map_err(|_| bad(path, "image too wide"))?,
        u32::try_from(h).map_err(|_| bad(path, "image too tall"))?,
    );
    write_atomic(path, |f| {
        image::codecs::png::PngEncoder::new(f)
            .write_image(bytes, w32, h32, color)
            .map_err(|e| crate::error::Error::Output { path: path.to_path_buf(), msg: e.to_string() })
    })
}

fn valid(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

/// Writes depth as a 16-bit greyscale PNG: `round(depth * scale)` clamped to 1..=65535, invalid
/// (zero, negative, non-finite) pixels 0. With DTU millimetres, `scale = 1.0` keeps 1 mm steps.
pub fn write_depth_png16(path: &Path, depth: ArrayView2<f32>, scale: f32) -> Result<()> {
    if !(scale.is_finite() && scale > 0.0) {
        return Err(Error::InvalidOption {
            name: "depth png scale",
            value: scale.to_string(),
            msg: "must be a positive number".into(),
        });
    }
    let (h, w) = depth.dim();
    let mut bytes = crate::limits::try_with_capacity(w * h * 2, || {
        format!("writing {}: its {w}x{h} 16-bit pixels", path.display())
    })?;
    for &d in depth.iter() {
        let v = if valid(d) { (d * scale).round().clamp(1.0, 65535.0) as u16 } else { 0 };
        bytes.extend_from_slice(&v.to_ne_bytes());
    }
    write_png(path, &bytes, w, h, image::ExtendedColorType::L16)
}

// Viridis (perceptually uniform, CC0), nine evenly spaced stops.
const VIRIDIS: [[f32; 3]; 9] = [
    [68.0, 1.0, 84.0],
    [71.0, 44.0, 122.0],
    [59.0, 81.0, 139.0],
    [44.0, 113.0, 142.0],
    [33.0, 144.0, 141.0],
    [39.0, 173.0, 129.0],
    [92.0, 200.0, 99.0],
    [170.0, 220.0, 50.0],
    [253.0, 231.0, 37.0],
];

/// Colour of `t` in `[0, 1]` on the viridis map.
pub fn viridis(t: f32) -> [u8; 3] {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    let f = t * (VIRIDIS.len() - 1) as f32;
    let i = (f.floor() as usize).min(VIRIDIS.len() - 2);
    let a = f - i as f32;
    let mut out = [0u8; 3];
    for (c, o) in out.iter_mut().enumerate() {
        *o = (VIRIDIS[i][c] * (1.0 - a) + VIRIDIS[i + 1][c] * a).round() as u8;
    }
    out
}

/// Colourises depth with viridis (near dark, far bright) as `[H, W, 3]`. `range` defaults to the
/// 2nd and 98th percentiles of the valid depths; invalid pixels are black. The image and the
/// sorted depths are allocated fallibly ([`Error::OutOfMemory`] naming them).
pub fn colourise_depth(depth: ArrayView2<f32>, range: Option<(f32, f32)>) -> Result<Array3<u8>> {
    let (h, w) = depth.dim();
    let (lo, hi) = match range {
        Some(r) => r,
        None => {
            let n = depth.iter().filter(|&&d| valid(d)).count();
            let mut v = crate::limits::try_with_capacity(n, || {
                format!("colouring a {w}x{h} depth map: its {n} valid depths, sorted")
            })?;
            v.extend(depth.iter().copied().filter(|&d| valid(d)));
            if v.is_empty() {
                (0.0, 1.0)
            } else {
                v.sort_unstable_by(f32::total_cmp);
                let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
                (at(0.02), at(0.98))
            }
        }
    };
    let span = if hi > lo { hi - lo } else { 1.0 };
    let mut out = crate::limits::try_array(ndarray::Ix3(h, w, 3), 0u8, || {
        format!("colouring a {w}x{h} depth map: its RGB image")
    })?;
    for ((y, x), &d) in depth.indexed_iter() {
        if valid(d) {
            let c = viridis((d - lo) / span);
            for k in 0..3 {
                out[[y, x, k]] = c[k];
            }
        }
    }
    Ok(out)
}

/// Writes a colourised 8-bit RGB depth PNG (see [`colourise_depth`]).
pub fn write_depth_colour_png(path: &Path, depth: ArrayView2<f32>, range: Option<(f32, f32)>) -> Result<()> {
    let rgb = colourise_depth(depth, range)
        .map_err(|e| crate::limits::in_context(e, &format!("writing {}", path.display())))?;
    let (h, w, _) = rgb.dim();
    // Standard layout (made so above): its pixels are the PNG's bytes, no copy.
    let bytes =
        rgb.as_slice().ok_or_else(|| Error::Shape("the colourised depth is not contiguous".into()))?;
    write_png(path, bytes, w, h, image::ExtendedColorType::Rgb8)
}

/// Writes a confidence map in `[0, 1]` as an 8-bit greyscale PNG (`round(c * 255)`, NaN as 0).
pub fn write_confidence_png(path: &Path, confidence: ArrayView2<f32>) -> Result<()> {
    let (h, w) = confidence.dim();
    let mut bytes = crate::limits::try_with_capacity(w * h, || {
        format!("writing {}: its {w}x{h} pixels", path.display())
    })?;
    bytes.extend(confidence.iter().map(|&c| {
        if c.is_finite() {
            (c.clamp(0.0, 1.0) * 255.0).round() as u8
        } else {
            0
        }
    }));
    write_png(path, &bytes, w, h, image::ExtendedColorType::L8)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::array;

    #[test]
    fn pfm_round_trip_and_layout() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.pfm");
        let a = array![[1.0f32, 2.0, 3.0], [4.0, 5.0, f32::NAN]];
        write_pfm(&p, a.view()).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert!(bytes.starts_with(b"Pf\n3 2\n-1\n"));
        // First stored row is the bottom one.
        let first = f32::from_le_bytes(bytes[10..14].try_into().unwrap());
        assert_eq!(first, 4.0);
        let b = read_pfm(&p).unwrap();
        assert_eq!(b.dim(), (2, 3));
        assert_eq!(b[[0, 2]], 3.0);
        assert!(b[[1, 2]].is_nan());
        // No temporary files left behind.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn pfm_big_endian_and_errors() {
        let mut bytes = b"Pf 1 1 1.0\n".to_vec();
        bytes.extend_from_slice(&7.5f32.to_be_bytes());
        assert_eq!(parse_pfm(&bytes, Path::new("b.pfm")).unwrap()[[0, 0]], 7.5);
        let e = parse_pfm(b"Pf\n4 4\n-1\n\0\0", Path::new("t.pfm")).unwrap_err().to_string();
        assert!(e.starts_with("t.pfm:") && e.contains("truncated"), "{e}");
        assert!(parse_pfm(b"P6\n1 1\n255\n\0\0\0", Path::new("x")).is_err());
        assert!(read_pfm(Path::new("/nonexistent/x.pfm")).unwrap_err().to_string().contains("x.pfm"));
    }

    #[test]
    fn exr_writes_one_float_channel() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.exr");
        let a = array![[1.5f32, 2.0], [0.0, 900.25]];
        write_exr(&p, a.view(), ExrChannel::Z).unwrap();
        let img = exr::prelude::read_first_flat_layer_from_file(&p).unwrap();
        let layer = &img.layer_data;
        assert_eq!(layer.size.0, 2);
        assert_eq!(layer.channel_data.list.len(), 1);
        assert_eq!(layer.channel_data.list[0].name.to_string(), "Z");
        let v: Vec<f32> = match &layer.channel_data.list[0].sample_data {
            exr::prelude::FlatSamples::F32(v) => v.clone(),
            _ => panic!("not f32"),
        };
        assert_eq!(v, vec![1.5, 2.0, 0.0, 900.25]);
    }

    /// The same depth written twice gives the same bytes: the compressed blocks go in line order,
    /// not in the order the compressing threads finish them.
    #[test]
    fn exr_is_byte_identical_from_run_to_run() {
        let dir = tempfile::tempdir().unwrap();
        let a =
            Array2::from_shape_fn((512, 640), |(y, x)| ((y * 640 + x) as f32 * 0.37).sin() * 100.0 + 400.0);
        let first = dir.path().join("a.exr");
        write_exr(&first, a.view(), ExrChannel::Z).unwrap();
        let want = std::fs::read(&first).unwrap();
        for i in 0..8 {
            let p = dir.path().join(format!("b{i}.exr"));
            write_exr(&p, a.view(), ExrChannel::Z).unwrap();
            assert!(std::fs::read(&p).unwrap() == want, "write {i} differs from the first");
        }
    }

    #[test]
    fn pngs() {
        let dir = tempfile::tempdir().unwrap();
        let a = array![[500.4f32, 0.0], [f32::NAN, 700.0]];
        let p16 = dir.path().join("d16.png");
        write_depth_png16(&p16, a.view(), 1.0).unwrap();
        let img = image::open(&p16).unwrap().into_luma16();
        assert_eq!(img.get_pixel(0, 0).0[0], 500);
        assert_eq!(img.get_pixel(1, 0).0[0], 0);
        assert_eq!(img.get_pixel(1, 1).0[0], 700);
        let pc = dir.path().join("c.png");
        write_depth_colour_png(&pc, a.view(), None).unwrap();
        let img = image::open(&pc).unwrap().into_rgb8();
        assert_eq!(img.get_pixel(1, 0).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(0, 0).0, [68, 1, 84]);
        assert_eq!(img.get_pixel(1, 1).0, [253, 231, 37]);
        let pf = dir.path().join("conf.png");
        write_confidence_png(&pf, array![[0.0f32, 1.0, 0.5]].view()).unwrap();
        let img = image::open(&pf).unwrap().into_luma8();
        assert_eq!(img.as_raw(), &vec![0u8, 255, 128]);
    }
}
