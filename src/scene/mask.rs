//! Per-image masks: where a view may give no depth (sky, a turntable, everything but an object).
//!
//! A mask is an image of the same size as its photograph; a pixel whose colour channels are all
//! zero is masked (alpha is ignored), anything else is kept. Masked pixels get no depth (depth
//! maps hold 0 there) and so give no fused points; the network still sees the whole photograph, so
//! the sources of a masked view and the matching around the mask's edge are unchanged.
//!
//! Where masks are found ([`attach_masks`]): in the folder given by [`super::SceneOptions::masks`]
//! (`--masks DIR`), else in `masks/` beside the scene's `images/` folder (for a scene whose images
//! lie in the scene folder itself, as Middlebury's do: `SCENE/masks/`). The mask of the image
//! `images/REL` is `MASKS/REL.png` (COLMAP's naming: `0001.jpg.png`), else `MASKS/REL` with its
//! extension replaced by `.png` (`0001.png`). Images without a mask are unmasked, with one warning
//! naming them; a mask folder matching no image at all is an error (the names are wrong).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use ndarray::Array2;

use super::{Scene, View};
use crate::error::{Error, Result};

/// Where a view's mask comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum MaskSource {
    /// An image file (read at each use).
    File(PathBuf),
    /// Pixels in memory, `[H, W]`, 0 = masked (the Python module's arrays).
    Pixels(Arc<Array2<u8>>),
}

impl MaskSource {
    /// The mask's pixels at the size of its photograph (`[H, W]`, 0 = masked).
    pub fn load(&self) -> Result<Array2<u8>> {
        match self {
            MaskSource::Pixels(p) => Ok(p.as_ref().clone()),
            MaskSource::File(path) => read_mask_file(path),
        }
    }

    /// SHA-256 of what the mask says (its pixels as `H`, `W` and 0/1 bytes): the same mask in
    /// another file format or from memory hashes the same.
    pub fn sha256(&self) -> Result<String> {
        let m = self.load()?;
        let (h, w) = m.dim();
        let mut bytes = Vec::with_capacity(16 + m.len());
        bytes.extend((h as u64).to_le_bytes());
        bytes.extend((w as u64).to_le_bytes());
        bytes.extend(m.iter().map(|&v| u8::from(v != 0)));
        use sha2::Digest;
        Ok(sha2::Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect())
    }

    /// For messages.
    pub fn describe(&self) -> String {
        match self {
            MaskSource::File(p) => p.display().to_string(),
            MaskSource::Pixels(p) => format!("an in-memory {}x{} mask", p.dim().1, p.dim().0),
        }
    }
}

/// Reads a mask image: 0 where every colour channel is 0, 1 elsewhere.
pub fn read_mask_file(path: &Path) -> Result<Array2<u8>> {
    let bad = |msg: String| Error::Image { path: path.to_path_buf(), msg };
    let img = crate::io::images::open_image(path).map_err(|e| match e {
        Error::Image { msg, .. } => {
            bad(format!("the mask cannot be read: {msg} (write masks as 8-bit PNGs, 0 = masked)"))
        }
        other => other,
    })?;
    let (w, h) = (img.width(), img.height());
    // 16 bits keep a 1 of a 16-bit mask from rounding to 0.
    let rgb = img.into_rgb16();
    let raw = rgb.as_raw();
    let (w, h) = (w as usize, h as usize);
    Ok(Array2::from_shape_fn((h, w), |(y, x)| {
        let i = (y * w + x) * 3;
        u8::from(raw[i] != 0 || raw[i + 1] != 0 || raw[i + 2] != 0)
    }))
}

/// The mask folder of a scene whose images are in `image_dir`: `masks/` beside it when it is called
/// `images`, else `image_dir/masks`.
pub fn default_mask_dir(image_dir: &Path) -> PathBuf {
    match (image_dir.file_name(), image_dir.parent()) {
        (Some(n), Some(parent)) if n == "images" => parent.join("masks"),
        _ => image_dir.join("masks"),
    }
}

/// The candidate mask files of the image `image_path` (its name relative to `image_dir`).
fn candidates(mask_dir: &Path, image_dir: &Path, image_path: &Path) -> Vec<PathBuf> {
    let rel = image_path
        .strip_prefix(image_dir)
        .map(Path::to_path_buf)
        .unwrap_or_else(|_| image_path.file_name().map(PathBuf::from).unwrap_or_default());
    let mut with_png = mask_dir.join(&rel).into_os_string();
    with_png.push(".png");
    let mut out = vec![PathBuf::from(with_png)];
    let replaced = mask_dir.join(&rel).with_extension("png");
    if !out.contains(&replaced) {
        out.push(replaced);
    }
    out
}

/// `Some(path)` when the mask candidate `path` is a file, `None` when nothing is there; a name that
/// is there but is no readable file (a folder, a dangling or looping symbolic link) is an error
/// naming what it is, not a missing mask.
fn mask_candidate(path: &Path) -> Result<Option<PathBuf>> {
    let bad = |msg: String| Err(Error::Image { path: path.to_path_buf(), msg });
    let Ok(link) = std::fs::symlink_metadata(path) else { return Ok(None) };
    match std::fs::metadata(path) {
        Ok(m) if m.is_file() => Ok(Some(path.to_path_buf())),
        Ok(m) if m.is_dir() => bad("is where this image's mask would be, but it is a folder; make it a mask image".into()),
        Ok(_) => bad("is where this image's mask would be, but it is not a regular file".into()),
        Err(e) if link.file_type().is_symlink() => bad(format!(
            "is where this image's mask would be, but it is a symbolic link that cannot be followed (a dangling link \
             or a loop): {e}"
        )),
        Err(e) => bad(format!("is where this image's mask would be, but it cannot be read: {e}")),
    }
}

/// Finds the views' masks (see the module documentation): in `explicit` if given (an error if it
/// is not a folder), else in [`default_mask_dir`] of `image_dir` if that exists. Returns the folder
/// used, if any. Views keep a mask they already have.
pub fn attach_masks(scene: &mut Scene, image_dir: &Path, explicit: Option<&Path>) -> Result<Option<PathBuf>> {
    let dir = match explicit {
        Some(d) => {
            if !d.is_dir() {
                return Err(Error::InvalidOption {
                    name: "--masks",
                    value: d.display().to_string(),
                    msg: "is not a folder; give the folder of the masks (MASKS/NAME.png for images/NAME, 0 = masked)"
                        .into(),
                });
            }
            d.to_path_buf()
        }
        None => {
            let d = default_mask_dir(image_dir);
            if !d.is_dir() {
                return Ok(None);
            }
            d
        }
    };
    let same = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    };
    if same(&dir, image_dir) {
        return Err(Error::InvalidOption {
            name: "--masks",
            value: dir.display().to_string(),
            msg: "is the scene's image folder: each image would be read as its own mask (or a depth map as a mask); \
                  give the folder of the masks (MASKS/NAME.png for images/NAME, 0 = masked)"
                .into(),
        });
    }
    let images: Vec<PathBuf> = scene.views.iter().filter_map(|v| v.image_path.canonicalize().ok()).collect();
    let mut missing = Vec::new();
    let mut found = 0;
    for v in &mut scene.views {
        if v.mask.is_some() {
            continue;
        }
        let mut chosen = None;
        for c in candidates(&dir, image_dir, &v.image_path) {
            if let Some(path) = mask_candidate(&c)? {
                chosen = Some(path);
                break;
            }
        }
        match chosen {
            Some(path) => {
                if path.canonicalize().is_ok_and(|p| images.contains(&p)) {
                    return Err(Error::Image {
                        path,
                        msg: format!(
                            "is the mask of view {} and an image of the scene; masks and images must be different files",
                            v.name
                        ),
                    });
                }
                v.mask = Some(MaskSource::File(path));
                found += 1;
            }
            None => missing.push(v.name.clone()),
        }
    }
    if found == 0 && !missing.is_empty() {
        let example =
            scene.views.first().map(|v| candidates(&dir, image_dir, &v.image_path)).unwrap_or_default();
        return Err(Error::Scene(format!(
            "{}: no mask matches any image of the scene (the mask of {} would be {}); name each mask after its \
             image (NAME.png for images/NAME, or NAME with its extension replaced by .png), or remove the folder",
            dir.display(),
            scene.views.first().map(|v| v.image_path.display().to_string()).unwrap_or_default(),
            example.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" or ")
        )));
    }
    if !missing.is_empty() {
        tracing::warn!(
            "{}: no mask for {} of {} images ({}); they are not masked",
            dir.display(),
            missing.len(),
            scene.views.len(),
            missing.join(", ")
        );
    }
    tracing::info!(masks = %dir.display(), views = found, "masks");
    Ok(Some(dir))
}

impl View {
    /// The view's mask at the view's size (`[height, width]`, `true` = masked), or `None` when it
    /// has none. A mask of another size than the photograph is an error.
    pub fn load_mask(&self) -> Result<Option<Array2<bool>>> {
        let Some(src) = &self.mask else { return Ok(None) };
        let m = src.load()?;
        let (sw, sh) = self.source_size();
        let (h, w) = m.dim();
        if (w, h) != (sw as usize, sh as usize) {
            let msg = format!(
                "the mask of view {} is {w}x{h}, its image {} is {sw}x{sh}; a mask must have its image's size",
                self.name,
                self.image_path.display()
            );
            return Err(match src {
                MaskSource::File(p) => Error::Image { path: p.clone(), msg },
                MaskSource::Pixels(_) => Error::Shape(msg),
            });
        }
        let m = match &self.undistortion {
            Some(u) => u.mask(&m),
            None => m,
        };
        Ok(Some(m.mapv(|v| v == 0)))
    }
}

/// `mask` (`[H, W]`, `true` = masked) resized by nearest neighbour to `[h, w]`: output pixel `(x, y)`
/// takes the input pixel its centre falls in.
/// [`crate::Error::OutOfMemory`] when the system refuses the output.
pub fn resize_mask(mask: &Array2<bool>, h: usize, w: usize) -> crate::Result<Array2<bool>> {
    let (h0, w0) = mask.dim();
    let mut out =
        crate::limits::try_array(ndarray::Ix2(h, w), false, || format!("resizing a mask to {w}x{h}"))?;
    if (h0, w0) == (h, w) {
        out.assign(mask);
        return Ok(out);
    }
    if h0 == 0 || w0 == 0 {
        return Ok(out);
    }
    out.indexed_iter_mut().for_each(|((y, x), o)| {
        let sy = (((y as f64 + 0.5) * h0 as f64 / h as f64) as usize).min(h0 - 1);
        let sx = (((x as f64 + 0.5) * w0 as f64 / w as f64) as usize).min(w0 - 1);
        *o = mask[[sy, sx]];
    });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mask_names_follow_colmap_and_the_replaced_extension() {
        let c = candidates(Path::new("/s/masks"), Path::new("/s/images"), Path::new("/s/images/a/0001.jpg"));
        assert_eq!(c, vec![PathBuf::from("/s/masks/a/0001.jpg.png"), PathBuf::from("/s/masks/a/0001.png")]);
        let c = candidates(Path::new("/m"), Path::new("/s/images"), Path::new("/s/images/0001.png"));
        assert_eq!(c, vec![PathBuf::from("/m/0001.png.png"), PathBuf::from("/m/0001.png")]);
        assert_eq!(default_mask_dir(Path::new("/s/images")), PathBuf::from("/s/masks"));
        assert_eq!(default_mask_dir(Path::new("/s/dino")), PathBuf::from("/s/dino/masks"));
    }

    #[test]
    fn nearest_resize_takes_the_pixel_under_each_centre() {
        let m = Array2::from_shape_fn((4, 6), |(y, x)| x >= 3 && y < 2);
        let half = resize_mask(&m, 2, 3).unwrap();
        assert_eq!(half, Array2::from_shape_fn((2, 3), |(y, x)| x >= 1 && y == 0));
        assert_eq!(resize_mask(&m, 4, 6).unwrap(), m);
        let up = resize_mask(&m, 8, 12).unwrap();
        assert_eq!(up.iter().filter(|&&v| v).count(), 4 * m.iter().filter(|&&v| v).count());
    }
}
