//! COLMAP's binary model files (`cameras.bin`, `images.bin`, `points3D.bin`).

use super::*;

// ---------------------------------------------------------------------------------------------
// Binary format

pub(super) struct BinReader<'a> {
    path: &'a Path,
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> BinReader<'a> {
    fn new(path: &'a Path, bytes: &'a [u8]) -> Self {
        Self { path, bytes, pos: 0 }
    }

    fn corrupt(&self, offset: usize, msg: impl Into<String>) -> Error {
        Error::Corrupt { path: self.path.to_path_buf(), offset, msg: msg.into() }
    }

    fn take<const N: usize>(&mut self, what: &str) -> Result<[u8; N]> {
        let left = self.bytes.len() - self.pos;
        if left < N {
            return Err(self.corrupt(
                self.pos,
                format!(
                    "the file ends inside {what} ({left} byte(s) left, {N} needed); it is truncated or not a \
                     COLMAP binary model: re-export it with `colmap model_converter --output_type BIN`"
                ),
            ));
        }
        let mut out = [0u8; N];
        out.copy_from_slice(&self.bytes[self.pos..self.pos + N]);
        self.pos += N;
        Ok(out)
    }

    fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.take::<1>(what)?[0])
    }
    fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(what)?))
    }
    fn i32(&mut self, what: &str) -> Result<i32> {
        Ok(i32::from_le_bytes(self.take(what)?))
    }
    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(what)?))
    }
    fn f64(&mut self, what: &str) -> Result<f64> {
        Ok(f64::from_le_bytes(self.take(what)?))
    }

    /// A record count, checked against the bytes left (each record needs at least `min_size`).
    fn count(&mut self, what: &str, min_size: usize) -> Result<usize> {
        let at = self.pos;
        let n = self.u64(what)?;
        let left = (self.bytes.len() - self.pos) as u64;
        if n.checked_mul(min_size as u64).is_none_or(|need| need > left) {
            return Err(self.corrupt(
                at,
                format!(
                    "{what} is {n}, but only {left} byte(s) follow (each needs at least {min_size}); the file is \
                     truncated or not a COLMAP binary model"
                ),
            ));
        }
        Ok(n as usize)
    }

    fn cstr(&mut self, what: &str) -> Result<String> {
        let at = self.pos;
        let Some(len) = self.bytes[self.pos..].iter().position(|&b| b == 0) else {
            return Err(
                self.corrupt(at, format!("{what} has no terminating NUL byte; the file is truncated"))
            );
        };
        let raw = &self.bytes[self.pos..self.pos + len];
        self.pos += len + 1;
        String::from_utf8(raw.to_vec()).map_err(|_| self.corrupt(at, format!("{what} is not valid UTF-8")))
    }

    fn finish(&self) -> Result<()> {
        if self.pos != self.bytes.len() {
            return Err(self.corrupt(
                self.pos,
                format!(
                    "{} byte(s) follow the last record; the file is corrupt or not a COLMAP binary model",
                    self.bytes.len() - self.pos
                ),
            ));
        }
        Ok(())
    }
}

pub(super) fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// Reads `cameras.bin`.
pub fn read_cameras_bin(path: &Path) -> Result<BTreeMap<u32, ColmapCamera>> {
    parse_cameras_bin(&read_bytes(path)?, path)
}

/// Parses the bytes of a `cameras.bin` file; `path` is only used in error messages.
pub fn parse_cameras_bin(bytes: &[u8], path: &Path) -> Result<BTreeMap<u32, ColmapCamera>> {
    let mut r = BinReader::new(path, bytes);
    let n = r.count("the camera count", 24)?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let at = r.pos;
        let id = r.u32("a camera id")?;
        let model_at = r.pos;
        let model_id = r.i32("a camera model id")?;
        let model = CameraModel::from_id(model_id).ok_or_else(|| {
            r.corrupt(
                model_at,
                format!("camera {id} has model id {model_id}, which COLMAP does not define (0..=11)"),
            )
        })?;
        let width = r.u64("a camera width")?;
        let height = r.u64("a camera height")?;
        let params =
            (0..model.num_params()).map(|_| r.f64("camera parameters")).collect::<Result<Vec<f64>>>()?;
        if out.insert(id, ColmapCamera { id, model, width, height, params }).is_some() {
            return Err(r.corrupt(at, format!("camera id {id} appears twice")));
        }
    }
    r.finish()?;
    Ok(out)
}

/// Reads `images.bin`.
pub fn read_images_bin(path: &Path) -> Result<BTreeMap<u32, ColmapImage>> {
    parse_images_bin(&read_bytes(path)?, path)
}

/// Parses the bytes of a `images.bin` file; `path` is only used in error messages.
pub fn parse_images_bin(bytes: &[u8], path: &Path) -> Result<BTreeMap<u32, ColmapImage>> {
    let mut r = BinReader::new(path, bytes);
    let n = r.count("the image count", 73)?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let at = r.pos;
        let id = r.u32("an image id")?;
        let mut qvec = [0.0; 4];
        for q in &mut qvec {
            *q = r.f64("an image rotation")?;
        }
        let mut tvec = [0.0; 3];
        for t in &mut tvec {
            *t = r.f64("an image translation")?;
        }
        let camera_id = r.u32("an image's camera id")?;
        let name = r.cstr("an image name")?;
        let np = r.count(&format!("the keypoint count of image {id} ({name})"), 24)?;
        let mut points2d = Vec::with_capacity(np);
        for _ in 0..np {
            let x = r.f64("a keypoint")?;
            let y = r.f64("a keypoint")?;
            let pid = r.u64("a keypoint's 3D point id")?;
            points2d.push(Point2D { xy: [x, y], point3d_id: (pid != INVALID_POINT3D).then_some(pid) });
        }
        if out.insert(id, ColmapImage { id, qvec, tvec, camera_id, name, points2d }).is_some() {
            return Err(r.corrupt(at, format!("image id {id} appears twice")));
        }
    }
    r.finish()?;
    Ok(out)
}

/// Reads `points3D.bin`.
pub fn read_points3d_bin(path: &Path) -> Result<BTreeMap<u64, ColmapPoint3D>> {
    parse_points3d_bin(&read_bytes(path)?, path)
}

/// Parses the bytes of a `points3d.bin` file; `path` is only used in error messages.
pub fn parse_points3d_bin(bytes: &[u8], path: &Path) -> Result<BTreeMap<u64, ColmapPoint3D>> {
    let mut r = BinReader::new(path, bytes);
    let n = r.count("the point count", 51)?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let at = r.pos;
        let id = r.u64("a point id")?;
        let mut xyz = [0.0; 3];
        for v in &mut xyz {
            *v = r.f64("a point position")?;
        }
        let mut rgb = [0u8; 3];
        for c in &mut rgb {
            *c = r.u8("a point colour")?;
        }
        let error = r.f64("a point error")?;
        let nt = r.count(&format!("the track length of point {id}"), 8)?;
        let mut track = Vec::with_capacity(nt);
        for _ in 0..nt {
            let image_id = r.u32("a track element")?;
            let point2d_idx = r.u32("a track element")?;
            track.push(TrackElement { image_id, point2d_idx });
        }
        if out.insert(id, ColmapPoint3D { id, xyz, rgb, error, track }).is_some() {
            return Err(r.corrupt(at, format!("point id {id} appears twice")));
        }
    }
    r.finish()?;
    Ok(out)
}
