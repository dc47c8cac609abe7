//! MVSNet camera files (`cams/<stem>_cam.txt`).
//!
//! Layout: a line `extrinsic`, the 4x4 world-to-camera matrix, a line `intrinsic`, the 3x3 K, then an
//! optional depth line `depth_min depth_interval [num_depth [depth_max]]`. Real files vary: blank lines
//! anywhere, extra whitespace, a 3x4 extrinsic without its `0 0 0 1` row, no depth line at all. The
//! parser accepts those and reports anything else with the file and 1-based line.

use std::io::Write;
use std::path::Path;

use nalgebra::{Matrix3, Matrix4};

use crate::error::{Error, Result};
use crate::geometry::camera::{check_camera, Camera, CameraCheck, DepthRange};

/// Reads and parses a camera file. Returns the camera and the depth range when the file has one.
pub fn read_cam_file(path: &Path) -> Result<(Camera, Option<DepthRange>)> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_cam(&text, path)
}

/// Parses the text of a camera file; `path` is only used in error messages.
pub fn parse_cam(text: &str, path: &Path) -> Result<(Camera, Option<DepthRange>)> {
    // A UTF-8 byte order mark (some Windows editors write one) is not part of the first line.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let lines: Vec<(usize, Vec<&str>)> = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.split_whitespace().collect::<Vec<_>>()))
        .filter(|(_, t)| !t.is_empty() && !t[0].starts_with('#'))
        .collect();
    let last_line = text.lines().count().max(1);
    let mut pos = 0usize;

    expect_keyword(&lines, &mut pos, "extrinsic", path, last_line)?;
    let ext_line = lines[pos - 1].0;
    let ext = read_numbers(&lines, &mut pos, 16, Some(12), "extrinsic", path, last_line)?;
    let mut e = Matrix4::identity();
    for (i, v) in ext.iter().enumerate() {
        e[(i / 4, i % 4)] = *v;
    }
    if ext.len() == 16 {
        let bottom = [e[(3, 0)], e[(3, 1)], e[(3, 2)], e[(3, 3)]];
        let ok = bottom.iter().zip([0.0, 0.0, 0.0, 1.0]).all(|(a, b)| (a - b).abs() < 1e-6);
        if !ok {
            return Err(Error::parse(
                path,
                ext_line,
                format!(
                    "the last row of the extrinsic matrix is {bottom:?}; a world-to-camera matrix needs `0 0 0 1`"
                ),
            ));
        }
    }

    expect_keyword(&lines, &mut pos, "intrinsic", path, last_line)?;
    let int_line = lines[pos - 1].0;
    let kv = read_numbers(&lines, &mut pos, 9, None, "intrinsic", path, last_line)?;
    let k = Matrix3::from_row_slice(&kv);
    if k.try_inverse().is_none() || k[(0, 0)] == 0.0 || k[(1, 1)] == 0.0 {
        return Err(Error::parse(
            path,
            int_line,
            "the intrinsic matrix is singular (a focal length is 0); check the calibration",
        ));
    }

    let depth = match lines.get(pos) {
        None => None,
        Some((line, toks)) => {
            let range = parse_depth_line(toks, *line, path)?;
            pos += 1;
            Some(range)
        }
    };
    if let Some((line, _)) = lines.get(pos) {
        tracing::debug!("{}:{line}: ignoring text after the depth line", path.display());
    }

    let mut camera = Camera::new(k, e);
    match check_camera(&mut camera) {
        Ok(CameraCheck::Valid) => {}
        Ok(CameraCheck::Orthonormalised { error }) => tracing::warn!(
            "{}:{ext_line}: the extrinsic rotation is not orthonormal (|R^T R - I| = {error:.2e}); using the nearest rotation",
            path.display()
        ),
        Err(msg) => {
            let line = if msg.contains("extrinsic") { ext_line } else { int_line };
            return Err(Error::parse(path, line, msg));
        }
    }
    Ok((camera, depth))
}

fn expect_keyword(
    lines: &[(usize, Vec<&str>)],
    pos: &mut usize,
    word: &str,
    path: &Path,
    last_line: usize,
) -> Result<()> {
    match lines.get(*pos) {
        Some((_, toks)) if toks.len() == 1 && toks[0].eq_ignore_ascii_case(word) => {
            *pos += 1;
            Ok(())
        }
        Some((line, toks)) => {
            Err(Error::parse(path, *line, format!("expected the line `{word}`, found `{}`", toks.join(" "))))
        }
        None => Err(Error::parse(
            path,
            last_line,
            format!("the file ends before the `{word}` line; is this an MVSNet cam file?"),
        )),
    }
}

/// Reads `want` numbers from consecutive lines (any split over lines). `short` is an accepted
/// smaller count when the next line is a keyword (a 3x4 extrinsic).
fn read_numbers(
    lines: &[(usize, Vec<&str>)],
    pos: &mut usize,
    want: usize,
    short: Option<usize>,
    what: &str,
    path: &Path,
    last_line: usize,
) -> Result<Vec<f64>> {
    let mut out = Vec::with_capacity(want);
    while out.len() < want {
        let Some((line, toks)) = lines.get(*pos) else {
            return Err(Error::parse(
                path,
                last_line,
                format!("the file ends inside the {what} matrix ({} of {want} numbers)", out.len()),
            ));
        };
        let is_keyword = toks.len() == 1 && toks[0].chars().all(|c| c.is_ascii_alphabetic());
        if is_keyword && short == Some(out.len()) {
            return Ok(out);
        }
        if out.len() + toks.len() > want {
            return Err(Error::parse(
                path,
                *line,
                format!(
                    "too many numbers for the {what} matrix: it needs {want}, this line brings the count to {}",
                    out.len() + toks.len()
                ),
            ));
        }
        for t in toks {
            match t.parse::<f64>() {
                Ok(v) if v.is_finite() => out.push(v),
                _ => {
                    return Err(Error::parse(
                        path,
                        *line,
                        format!(
                            "expected a number of the {what} matrix, found `{t}` ({} of {want} numbers read)",
                            out.len()
                        ),
                    ))
                }
            }
        }
        *pos += 1;
    }
    Ok(out)
}

fn parse_depth_line(toks: &[&str], line: usize, path: &Path) -> Result<DepthRange> {
    if !(2..=4).contains(&toks.len()) {
        return Err(Error::parse(
            path,
            line,
            format!(
                "expected the depth line `depth_min depth_interval [num_depth [depth_max]]` (2 to 4 numbers), found `{}`",
                toks.join(" ")
            ),
        ));
    }
    let mut v = Vec::with_capacity(4);
    for t in toks {
        match t.parse::<f64>() {
            Ok(x) if x.is_finite() => v.push(x),
            _ => {
                return Err(Error::parse(
                    path,
                    line,
                    format!("expected a number on the depth line, found `{t}`"),
                ))
            }
        }
    }
    let (min, interval) = (v[0], v[1]);
    if min < 0.0 {
        return Err(Error::parse(path, line, format!("depth_min {min} is negative")));
    }
    if interval <= 0.0 {
        return Err(Error::parse(path, line, format!("depth_interval {interval} must be positive")));
    }
    let (num, max) = match v.len() {
        2 => (None, None),
        _ => {
            // The files store the count as a float at times ("192.0"): truncate like int().
            let n = v[2].trunc();
            if !(1.0..=1e7).contains(&n) {
                return Err(Error::parse(
                    path,
                    line,
                    format!("num_depth {} must be a positive whole number", v[2]),
                ));
            }
            let n = n as u32;
            let max = if v.len() == 4 { v[3] } else { min + f64::from(n) * interval };
            if max <= min {
                return Err(Error::parse(
                    path,
                    line,
                    format!("depth_max {max} must be larger than depth_min {min}"),
                ));
            }
            (Some(n), Some(max))
        }
    };
    Ok(DepthRange { min, interval, max, num })
}

/// Formats a camera (and depth range) in the MVSNet cam-file layout.
pub fn format_cam(camera: &Camera, depth: Option<&DepthRange>) -> String {
    let mut s = String::from("extrinsic\n");
    for r in 0..4 {
        let row: Vec<String> = (0..4).map(|c| format!("{}", camera.extrinsic[(r, c)])).collect();
        s.push_str(&row.join(" "));
        s.push('\n');
    }
    s.push_str("\nintrinsic\n");
    for r in 0..3 {
        let row: Vec<String> = (0..3).map(|c| format!("{}", camera.k[(r, c)])).collect();
        s.push_str(&row.join(" "));
        s.push('\n');
    }
    if let Some(d) = depth {
        s.push('\n');
        s.push_str(&format!("{} {}", d.min, d.interval));
        match (d.num, d.max) {
            (Some(n), Some(m)) => s.push_str(&format!(" {n} {m}")),
            (Some(n), None) => s.push_str(&format!(" {n}")),
            // A maximum without a count cannot be written in this format; the count it implies is kept.
            (None, Some(m)) => {
                let n = ((m - d.min) / d.interval).round().max(1.0);
                s.push_str(&format!(" {n} {m}"));
            }
            (None, None) => {}
        }
        s.push('\n');
    }
    s
}

/// Writes a camera file atomically (temporary file in the same folder, then rename).
pub fn write_cam_file(path: &Path, camera: &Camera, depth: Option<&DepthRange>) -> Result<()> {
    let text = format_cam(camera, depth);
    crate::io::depth_maps::write_atomic(path, |w| {
        w.write_all(text.as_bytes()).map_err(|e| Error::io(path, e))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const DTU: &str = "extrinsic\n0.970262647 0.00747990655 0.241938785 -191.019608\n\
        -0.0147428662 0.999492884 0.0282234196 3.28830266\n\
        -0.241605014 -0.0309510026 0.969881058 22.5401211\n0 0 0 1\n\n\
        intrinsic\n2892.33057 -0.000229853045 823.205505\n0 2883.17554 619.070923\n0 0 1\n\n425 2.5\n";

    fn p() -> &'static Path {
        Path::new("x_cam.txt")
    }

    #[test]
    fn parses_dtu_layout() {
        let (cam, d) = parse_cam(DTU, p()).unwrap();
        assert_eq!(cam.k[(0, 2)], 823.205505);
        assert_eq!(cam.extrinsic[(0, 3)], -191.019608);
        assert_eq!(d, Some(DepthRange { min: 425.0, interval: 2.5, max: None, num: None }));
    }

    #[test]
    fn three_and_four_fields() {
        let t3 = DTU.replace("425 2.5", "425 2.5 192");
        let (_, d) = parse_cam(&t3, p()).unwrap();
        let d = d.unwrap();
        assert_eq!(d.num, Some(192));
        assert!((d.max.unwrap() - (425.0 + 192.0 * 2.5)).abs() < 1e-9);
        let t4 = DTU.replace("425 2.5", "  425   2.5 \t 192.0   935 ");
        let (_, d) = parse_cam(&t4, p()).unwrap();
        assert_eq!(d.unwrap().max, Some(935.0));
    }

    #[test]
    fn no_depth_line_and_blank_lines() {
        let t = DTU.replace("425 2.5\n", "").replace('\n', "\n\n  \n");
        let (cam, d) = parse_cam(&t, p()).unwrap();
        assert!(d.is_none());
        assert_eq!(cam.k[(1, 1)], 2883.17554);
    }

    #[test]
    fn three_by_four_extrinsic() {
        let t = DTU.replace("0 0 0 1\n", "");
        let (cam, _) = parse_cam(&t, p()).unwrap();
        assert_eq!(cam.extrinsic[(3, 3)], 1.0);
        assert_eq!(cam.extrinsic[(3, 0)], 0.0);
    }

    #[test]
    fn errors_name_the_line() {
        let t = DTU.replace("0 2883.17554 619.070923", "0 2883.17554 abc");
        let e = parse_cam(&t, p()).unwrap_err().to_string();
        assert!(e.starts_with("x_cam.txt:9:"), "{e}");
        let t = DTU.replace("425 2.5", "425");
        let e = parse_cam(&t, p()).unwrap_err().to_string();
        assert!(e.starts_with("x_cam.txt:12:"), "{e}");
        let e = parse_cam("intrinsic\n", p()).unwrap_err().to_string();
        assert!(e.starts_with("x_cam.txt:1:"), "{e}");
        let t = DTU.replace("425 2.5", "425 -2.5");
        assert!(parse_cam(&t, p()).is_err());
    }

    #[test]
    fn format_round_trips() {
        let (cam, d) = parse_cam(DTU, p()).unwrap();
        let s = format_cam(&cam, d.as_ref());
        let (cam2, d2) = parse_cam(&s, p()).unwrap();
        assert_eq!(cam, cam2);
        assert_eq!(d, d2);
        let full = DepthRange { min: 1.0, interval: 0.5, max: Some(9.0), num: Some(16) };
        let (_, d3) = parse_cam(&format_cam(&cam, Some(&full)), p()).unwrap();
        assert_eq!(d3, Some(full));
    }
}
