//! COLMAP's text model files (`cameras.txt`, `images.txt`, `points3D.txt`).

use super::*;

// ---------------------------------------------------------------------------------------------
// Text format

/// Lines of a text file with their 1-based numbers, trimmed.
pub(super) fn numbered_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    // A UTF-8 byte order mark (some Windows editors write one) is not part of the first line.
    text.strip_prefix('\u{feff}').unwrap_or(text).lines().enumerate().map(|(i, l)| (i + 1, l.trim()))
}

pub(super) fn is_data(line: &str) -> bool {
    !line.is_empty() && !line.starts_with('#')
}

pub(super) fn field<T: std::str::FromStr>(
    tok: Option<&str>,
    path: &Path,
    line: usize,
    what: &str,
) -> Result<T> {
    let Some(tok) = tok else {
        return Err(Error::parse(path, line, format!("the line ends before {what}")));
    };
    tok.parse::<T>().map_err(|_| Error::parse(path, line, format!("expected {what}, found `{tok}`")))
}

pub(super) fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| Error::io(path, e))
}

/// Reads `cameras.txt` (`CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]` per line, `#` comments).
pub fn read_cameras_text(path: &Path) -> Result<BTreeMap<u32, ColmapCamera>> {
    parse_cameras_text(&read_text(path)?, path)
}

/// Parses the text of a `cameras.txt` file; `path` is only used in error messages.
pub fn parse_cameras_text(text: &str, path: &Path) -> Result<BTreeMap<u32, ColmapCamera>> {
    let mut out = BTreeMap::new();
    for (ln, line) in numbered_lines(text).filter(|(_, l)| is_data(l)) {
        let mut t = line.split_whitespace();
        let id: u32 = field(t.next(), path, ln, "a camera id")?;
        let name: String = field(t.next(), path, ln, "a camera model name")?;
        let model = CameraModel::from_name(&name).ok_or_else(|| {
            let known: Vec<&str> = MODELS.iter().map(|m| m.2).collect();
            Error::parse(
                path,
                ln,
                format!("unknown camera model `{name}`; COLMAP's are {}", known.join(", ")),
            )
        })?;
        let width: u64 = field(t.next(), path, ln, "the image width")?;
        let height: u64 = field(t.next(), path, ln, "the image height")?;
        let params: Vec<f64> = t
            .map(|s| {
                s.parse::<f64>()
                    .map_err(|_| Error::parse(path, ln, format!("expected a parameter, found `{s}`")))
            })
            .collect::<Result<_>>()?;
        if params.len() != model.num_params() {
            return Err(Error::parse(
                path,
                ln,
                format!(
                    "camera {id}: the {name} model has {} parameters, the line gives {}",
                    model.num_params(),
                    params.len()
                ),
            ));
        }
        if out.insert(id, ColmapCamera { id, model, width, height, params }).is_some() {
            return Err(Error::parse(path, ln, format!("camera id {id} appears twice")));
        }
    }
    Ok(out)
}

/// Splits off the first `n` whitespace-separated fields; the rest of the line (trimmed) follows.
pub(super) fn split_fields(line: &str, n: usize) -> (Vec<&str>, &str) {
    let mut fields = Vec::with_capacity(n);
    let mut rest = line.trim_start();
    while fields.len() < n && !rest.is_empty() {
        let end = rest.find(char::is_whitespace).unwrap_or(rest.len());
        fields.push(&rest[..end]);
        rest = rest[end..].trim_start();
    }
    (fields, rest.trim_end())
}

/// Reads `images.txt`: per image a line `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME` and the
/// line after it `X Y POINT3D_ID ...` (possibly empty; `-1` for keypoints without a 3D point).
pub fn read_images_text(path: &Path) -> Result<BTreeMap<u32, ColmapImage>> {
    parse_images_text(&read_text(path)?, path)
}

/// Parses the text of a `images.txt` file; `path` is only used in error messages.
pub fn parse_images_text(text: &str, path: &Path) -> Result<BTreeMap<u32, ColmapImage>> {
    let mut lines = numbered_lines(text);
    let mut out = BTreeMap::new();
    while let Some((ln, line)) = lines.next() {
        if !is_data(line) {
            continue;
        }
        let (f, name) = split_fields(line, 9);
        let mut t = f.iter().copied();
        let id: u32 = field(t.next(), path, ln, "an image id")?;
        let mut qvec = [0.0; 4];
        for q in &mut qvec {
            *q = field(t.next(), path, ln, "a quaternion component (QW QX QY QZ)")?;
        }
        let mut tvec = [0.0; 3];
        for v in &mut tvec {
            *v = field(t.next(), path, ln, "a translation component (TX TY TZ)")?;
        }
        let camera_id: u32 = field(t.next(), path, ln, "the camera id")?;
        if name.is_empty() {
            return Err(Error::parse(path, ln, format!("image {id}: the line ends before the image name")));
        }
        let mut points2d = Vec::new();
        if let Some((pln, pline)) = lines.next() {
            if pline.starts_with('#') {
                return Err(Error::parse(
                    path,
                    pln,
                    format!("expected the keypoint line (X Y POINT3D_ID ...) of image {id}, found a comment"),
                ));
            }
            let toks: Vec<&str> = pline.split_whitespace().collect();
            if !toks.len().is_multiple_of(3) {
                return Err(Error::parse(
                    path,
                    pln,
                    format!(
                        "image {id}: keypoints come in triples X Y POINT3D_ID, found {} fields",
                        toks.len()
                    ),
                ));
            }
            points2d.reserve(toks.len() / 3);
            for c in toks.chunks(3) {
                let x: f64 = field(Some(c[0]), path, pln, "a keypoint x")?;
                let y: f64 = field(Some(c[1]), path, pln, "a keypoint y")?;
                let pid: i64 = field(Some(c[2]), path, pln, "a 3D point id (or -1)")?;
                let point3d_id = match pid {
                    -1 => None,
                    p if p >= 0 => Some(p as u64),
                    p => {
                        return Err(Error::parse(
                            path,
                            pln,
                            format!("invalid 3D point id {p} (ids are >= 0, or -1 for none)"),
                        ))
                    }
                };
                points2d.push(Point2D { xy: [x, y], point3d_id });
            }
        }
        let image = ColmapImage { id, qvec, tvec, camera_id, name: name.to_string(), points2d };
        if out.insert(id, image).is_some() {
            return Err(Error::parse(path, ln, format!("image id {id} appears twice")));
        }
    }
    Ok(out)
}

/// Reads `points3D.txt` (`POINT3D_ID X Y Z R G B ERROR TRACK[] as (IMAGE_ID, POINT2D_IDX)`).
pub fn read_points3d_text(path: &Path) -> Result<BTreeMap<u64, ColmapPoint3D>> {
    parse_points3d_text(&read_text(path)?, path)
}

/// Parses the text of a `points3d.txt` file; `path` is only used in error messages.
pub fn parse_points3d_text(text: &str, path: &Path) -> Result<BTreeMap<u64, ColmapPoint3D>> {
    let mut out = BTreeMap::new();
    for (ln, line) in numbered_lines(text).filter(|(_, l)| is_data(l)) {
        let mut t = line.split_whitespace();
        let id: u64 = field(t.next(), path, ln, "a point id")?;
        let mut xyz = [0.0; 3];
        for v in &mut xyz {
            *v = field(t.next(), path, ln, "a coordinate (X Y Z)")?;
        }
        let mut rgb = [0u8; 3];
        for c in &mut rgb {
            *c = field(t.next(), path, ln, "a colour component (R G B, 0..255)")?;
        }
        let error: f64 = field(t.next(), path, ln, "the reprojection error")?;
        let rest: Vec<&str> = t.collect();
        if !rest.len().is_multiple_of(2) {
            return Err(Error::parse(
                path,
                ln,
                format!(
                    "point {id}: the track comes in pairs IMAGE_ID POINT2D_IDX, found {} fields",
                    rest.len()
                ),
            ));
        }
        let mut track = Vec::with_capacity(rest.len() / 2);
        for c in rest.chunks(2) {
            let image_id: u32 = field(Some(c[0]), path, ln, "a track image id")?;
            let point2d_idx: u32 = field(Some(c[1]), path, ln, "a track keypoint index")?;
            track.push(TrackElement { image_id, point2d_idx });
        }
        if out.insert(id, ColmapPoint3D { id, xyz, rgb, error, track }).is_some() {
            return Err(Error::parse(path, ln, format!("point id {id} appears twice")));
        }
    }
    Ok(out)
}
