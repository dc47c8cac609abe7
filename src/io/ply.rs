//! PLY point clouds: writing the fused cloud (atomically) and reading vertices back.
//!
//! Written layout, one `vertex` element: `float x, y, z, nx, ny, nz` and `uchar red, green, blue`,
//! binary little-endian (27 bytes a vertex) or ASCII. The file is written to a temporary file in the
//! destination folder, synced and renamed over the destination, so readers never see a partial file.
//!
//! [`read_ply`] reads the `vertex` element of ASCII, binary little- and big-endian files with any
//! scalar property types (`x y z` required, `nx ny nz` and `red green blue` optional; other
//! properties are skipped), which covers this writer and COLMAP's `fused.ply`.

use std::fs;
use std::io::{BufWriter, Write};
use std::path::Path;

use crate::error::{Error, Result};
use crate::fusion::FusedCloud;

/// Encoding of the vertex data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PlyFormat {
    #[default]
    BinaryLittleEndian,
    Ascii,
}

/// Vertices read from a PLY file.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PlyData {
    pub points: Vec<[f32; 3]>,
    pub normals: Option<Vec<[f32; 3]>>,
    pub colors: Option<Vec<[u8; 3]>>,
}

/// Write the fused cloud as PLY, atomically.
pub fn write_ply(path: impl AsRef<Path>, cloud: &FusedCloud, format: PlyFormat) -> Result<()> {
    write_ply_points(path, &cloud.points, &cloud.normals, &cloud.colors, format)
}

/// Write points with normals and colours (all three the same length) as PLY, atomically.
pub fn write_ply_points(
    path: impl AsRef<Path>,
    points: &[[f32; 3]],
    normals: &[[f32; 3]],
    colors: &[[u8; 3]],
    format: PlyFormat,
) -> Result<()> {
    let path = path.as_ref();
    if normals.len() != points.len() || colors.len() != points.len() {
        return Err(Error::Output {
            path: path.to_path_buf(),
            msg: format!(
                "{} points but {} normals and {} colours",
                points.len(),
                normals.len(),
                colors.len()
            ),
        });
    }
    write_atomically(path, |w| {
        write_header(w, format, points.len())?;
        write_vertices(w, format, points, normals, colors)
    })
}

/// The header [`write_ply_points`] writes for `count` vertices.
pub(crate) fn write_header(w: &mut impl Write, format: PlyFormat, count: usize) -> std::io::Result<()> {
    let fmt = match format {
        PlyFormat::BinaryLittleEndian => "binary_little_endian",
        PlyFormat::Ascii => "ascii",
    };
    write!(
        w,
        "ply\nformat {fmt} 1.0\ncomment written by cdsmvs\nelement vertex {count}\n\
         property float x\nproperty float y\nproperty float z\n\
         property float nx\nproperty float ny\nproperty float nz\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
}

/// The vertex records of [`write_ply_points`] (the three slices have one length).
pub(crate) fn write_vertices(
    w: &mut impl Write,
    format: PlyFormat,
    points: &[[f32; 3]],
    normals: &[[f32; 3]],
    colors: &[[u8; 3]],
) -> std::io::Result<()> {
    match format {
        PlyFormat::BinaryLittleEndian => {
            let mut rec = [0u8; 27];
            for ((p, n), c) in points.iter().zip(normals).zip(colors) {
                for (k, v) in p.iter().chain(n.iter()).enumerate() {
                    rec[k * 4..k * 4 + 4].copy_from_slice(&v.to_le_bytes());
                }
                rec[24..27].copy_from_slice(c);
                w.write_all(&rec)?;
            }
        }
        PlyFormat::Ascii => {
            for ((p, n), c) in points.iter().zip(normals).zip(colors) {
                // `{}` prints the shortest text that reads back to the same f32.
                writeln!(
                    w,
                    "{} {} {} {} {} {} {} {} {}",
                    p[0], p[1], p[2], n[0], n[1], n[2], c[0], c[1], c[2]
                )?;
            }
        }
    }
    Ok(())
}

/// Write through `fill` into a temporary file beside `path`, then rename it over `path`
/// ([`crate::io::atomic::write_atomic_io`]).
pub(crate) fn write_atomically(
    path: &Path,
    fill: impl FnOnce(&mut BufWriter<fs::File>) -> std::io::Result<()>,
) -> Result<()> {
    crate::io::atomic::write_atomic_io(path, fill)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Encoding {
    Ascii,
    Le,
    Be,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ScalarType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl ScalarType {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => ScalarType::I8,
            "uchar" | "uint8" => ScalarType::U8,
            "short" | "int16" => ScalarType::I16,
            "ushort" | "uint16" => ScalarType::U16,
            "int" | "int32" => ScalarType::I32,
            "uint" | "uint32" => ScalarType::U32,
            "float" | "float32" => ScalarType::F32,
            "double" | "float64" => ScalarType::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            ScalarType::I8 | ScalarType::U8 => 1,
            ScalarType::I16 | ScalarType::U16 => 2,
            ScalarType::I32 | ScalarType::U32 | ScalarType::F32 => 4,
            ScalarType::F64 => 8,
        }
    }

    fn read(self, b: &[u8], enc: Encoding) -> f64 {
        macro_rules! num {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                (if enc == Encoding::Be { <$t>::from_be_bytes(a) } else { <$t>::from_le_bytes(a) }) as f64
            }};
        }
        match self {
            ScalarType::I8 => b[0] as i8 as f64,
            ScalarType::U8 => b[0] as f64,
            ScalarType::I16 => num!(i16, 2),
            ScalarType::U16 => num!(u16, 2),
            ScalarType::I32 => num!(i32, 4),
            ScalarType::U32 => num!(u32, 4),
            ScalarType::F32 => num!(f32, 4),
            ScalarType::F64 => num!(f64, 8),
        }
    }
}

struct Element {
    name: String,
    count: usize,
    props: Vec<(String, ScalarType)>,
    has_list: bool,
}

/// Read the vertices of a PLY file (see the module documentation for what is supported).
pub fn read_ply(path: impl AsRef<Path>) -> Result<PlyData> {
    let path = path.as_ref();
    let bytes = crate::limits::read_file(path)?;
    parse_ply_bytes(&bytes, path)
}

/// Parses the bytes of a PLY file (see [`read_ply`]); `path` is only used in error messages.
pub fn parse_ply_bytes(bytes: &[u8], path: &Path) -> Result<PlyData> {
    parse_ply(bytes).map_err(|(line, msg)| Error::parse(path, line, msg))
}

fn parse_ply(bytes: &[u8]) -> std::result::Result<PlyData, (usize, String)> {
    // Header: text lines up to and including `end_header`.
    let mut pos = 0usize;
    let mut lines = Vec::new();
    loop {
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .ok_or((lines.len() + 1, "header has no end_header line".to_string()))?;
        let line = String::from_utf8_lossy(&bytes[pos..pos + end]).trim_end_matches('\r').to_string();
        pos += end + 1;
        let done = line.trim() == "end_header";
        lines.push(line);
        if done {
            break;
        }
    }
    if lines.first().map(|l| l.trim()) != Some("ply") {
        return Err((1, "not a PLY file (first line is not `ply`)".into()));
    }
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    for (i, line) in lines.iter().enumerate().skip(1) {
        let lineno = i + 1;
        let f: Vec<&str> = line.split_whitespace().collect();
        match f.first().copied() {
            None | Some("comment") | Some("obj_info") | Some("end_header") => {}
            Some("format") => {
                encoding = Some(match f.get(1).copied() {
                    Some("ascii") => Encoding::Ascii,
                    Some("binary_little_endian") => Encoding::Le,
                    Some("binary_big_endian") => Encoding::Be,
                    other => return Err((lineno, format!("unknown format {other:?}"))),
                });
            }
            Some("element") => {
                let (Some(name), Some(count)) = (f.get(1), f.get(2).and_then(|c| c.parse::<usize>().ok()))
                else {
                    return Err((lineno, format!("malformed element line `{line}`")));
                };
                elements.push(Element { name: name.to_string(), count, props: Vec::new(), has_list: false });
            }
            Some("property") => {
                let el = elements.last_mut().ok_or((lineno, "property before any element".to_string()))?;
                if f.get(1) == Some(&"list") {
                    el.has_list = true;
                    continue;
                }
                let (Some(ty), Some(name)) = (f.get(1).and_then(|t| ScalarType::parse(t)), f.get(2)) else {
                    return Err((lineno, format!("malformed property line `{line}`")));
                };
                el.props.push((name.to_string(), ty));
            }
            Some(other) => return Err((lineno, format!("unknown header keyword `{other}`"))),
        }
    }
    let encoding = encoding.ok_or((2, "no format line".to_string()))?;
    let header_lines = lines.len();
    let vi = elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or((header_lines, "no vertex element".to_string()))?;
    let vertex = &elements[vi];
    if vertex.has_list {
        return Err((header_lines, "list properties in the vertex element are not supported".into()));
    }
    let find = |n: &str| vertex.props.iter().position(|(p, _)| p == n);
    let (Some(ix), Some(iy), Some(iz)) = (find("x"), find("y"), find("z")) else {
        return Err((header_lines, "vertex element lacks x, y or z".into()));
    };
    let nidx = match (find("nx"), find("ny"), find("nz")) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        _ => None,
    };
    let cidx = match (find("red"), find("green"), find("blue")) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        _ => None,
    };

    let n = vertex.count;
    let mut values = vec![0.0f64; vertex.props.len()];
    // Room for the vertices the rest of the file can hold, not for what the header says: a
    // header of `element vertex 4000000000` in a small file asked for 432 MiB up front.
    let record = match encoding {
        Encoding::Ascii => 2 * vertex.props.len(),
        _ => vertex.props.iter().map(|(_, t)| t.size()).sum(),
    };
    let room = n.min((bytes.len() - pos) / record.max(1)).min(1 << 24);
    let mut out = PlyData {
        points: Vec::with_capacity(room),
        normals: nidx.map(|_| Vec::with_capacity(room)),
        colors: cidx.map(|_| Vec::with_capacity(room)),
    };
    let emit = |values: &[f64], out: &mut PlyData| {
        out.points.push([values[ix] as f32, values[iy] as f32, values[iz] as f32]);
        if let (Some(ni), Some(v)) = (nidx, out.normals.as_mut()) {
            v.push([values[ni[0]] as f32, values[ni[1]] as f32, values[ni[2]] as f32]);
        }
        if let (Some(ci), Some(v)) = (cidx, out.colors.as_mut()) {
            let c = |x: f64| x.round().clamp(0.0, 255.0) as u8;
            v.push([c(values[ci[0]]), c(values[ci[1]]), c(values[ci[2]])]);
        }
    };
    match encoding {
        Encoding::Ascii => {
            let text = String::from_utf8_lossy(&bytes[pos..]);
            let mut rows = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
            // Skip the rows of elements before the vertex element (one row per item).
            for e in &elements[..vi] {
                for _ in 0..e.count {
                    rows.next().ok_or((header_lines, format!("file ends inside element {}", e.name)))?;
                }
            }
            for k in 0..n {
                let (li, row) =
                    rows.next().ok_or((header_lines, format!("file ends after {k} of {n} vertices")))?;
                let mut it = row.split_whitespace();
                for (slot, (name, _)) in values.iter_mut().zip(&vertex.props) {
                    let tok = it
                        .next()
                        .ok_or((header_lines + li + 1, format!("vertex {k} lacks property {name}")))?;
                    *slot = tok.parse::<f64>().map_err(|_| {
                        (header_lines + li + 1, format!("vertex {k}: `{tok}` is not a number"))
                    })?;
                }
                emit(&values, &mut out);
            }
        }
        Encoding::Le | Encoding::Be => {
            for e in &elements[..vi] {
                if e.has_list {
                    return Err((
                        header_lines,
                        format!("cannot skip element {} with list properties", e.name),
                    ));
                }
                let size: usize = e.props.iter().map(|(_, t)| t.size()).sum();
                pos = pos
                    .checked_add(size.saturating_mul(e.count))
                    .filter(|&p| p <= bytes.len())
                    .ok_or((header_lines, format!("file ends inside element {}", e.name)))?;
            }
            let stride: usize = vertex.props.iter().map(|(_, t)| t.size()).sum();
            let needed = stride.checked_mul(n).ok_or((header_lines, "vertex count too large".to_string()))?;
            if bytes.len() - pos < needed {
                return Err((
                    header_lines,
                    format!(
                        "file holds {} bytes of vertex data, {n} vertices need {needed}",
                        bytes.len() - pos
                    ),
                ));
            }
            for rec in bytes[pos..pos + needed].chunks_exact(stride.max(1)).take(n) {
                let mut off = 0;
                for (slot, (_, ty)) in values.iter_mut().zip(&vertex.props) {
                    *slot = ty.read(&rec[off..], encoding);
                    off += ty.size();
                }
                emit(&values, &mut out);
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_foreign_layouts() {
        // Big-endian doubles, an extra property, no normals, a face element after the vertices.
        let mut bytes = b"ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty double x\n\
            property double y\nproperty double z\nproperty uchar alpha\nproperty uchar red\n\
            property uchar green\nproperty uchar blue\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n"
            .to_vec();
        for (p, c) in [([1.0f64, 2.0, 3.0], [10u8, 20, 30]), ([-1.5, 0.25, 8.0], [1, 2, 3])] {
            for v in p {
                bytes.extend_from_slice(&v.to_be_bytes());
            }
            bytes.push(255);
            bytes.extend_from_slice(&c);
        }
        let d = parse_ply(&bytes).unwrap();
        assert_eq!(d.points, vec![[1.0, 2.0, 3.0], [-1.5, 0.25, 8.0]]);
        assert_eq!(d.colors, Some(vec![[10, 20, 30], [1, 2, 3]]));
        assert_eq!(d.normals, None);
    }

    #[test]
    fn rejects_bad_files() {
        assert!(parse_ply(b"plx\nend_header\n").is_err());
        assert!(parse_ply(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n").is_err());
        let short = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n\0\0\0\0";
        let e = parse_ply(short).unwrap_err();
        assert!(e.1.contains("vertices need"), "{e:?}");
        let ascii = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 q\n";
        assert!(parse_ply(ascii).unwrap_err().1.contains("`q`"));
    }
}
