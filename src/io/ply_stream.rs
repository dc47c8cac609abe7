//! A PLY written point batch by point batch, for clouds too large to hold.
//!
//! The vertex count goes into the header, which comes first, so the vertices are streamed to a
//! temporary body file beside the destination; [`PlyStream::finish`] then writes the header and
//! copies the body behind it into the destination, atomically (the same temporary-file-and-rename
//! writer as [`super::ply::write_ply`], which gives the same bytes for the same points). Dropping an
//! unfinished stream removes the body file and leaves the destination untouched.

use std::fs::{self, File};
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use super::atomic::{temp_path, track, untrack};
use super::ply::{write_atomically, write_header, write_vertices, PlyFormat};
use crate::error::{Error, Result};

/// A PLY being written; see the module documentation.
pub struct PlyStream {
    path: PathBuf,
    body_path: PathBuf,
    body: Option<BufWriter<File>>,
    format: PlyFormat,
    count: usize,
}

impl PlyStream {
    /// Start writing `path` (its folder must exist).
    pub fn create(path: impl AsRef<Path>, format: PlyFormat) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let name = path
            .file_name()
            .ok_or_else(|| Error::Output { path: path.clone(), msg: "not a file path".into() })?
            .to_string_lossy()
            .into_owned();
        // The crate's one temporary-file naming, so a killed run's body is found and removed.
        let body_path = temp_path(&path.with_file_name(format!("{name}.body")));
        track(&body_path);
        let file = fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(&body_path)
            .map_err(|e| {
                untrack(&body_path);
                Error::io(&body_path, e)
            })?;
        Ok(Self { path, body_path, body: Some(BufWriter::with_capacity(1 << 20, file)), format, count: 0 })
    }

    /// Append points with their normals and colours (the three slices have one length).
    pub fn write(&mut self, points: &[[f32; 3]], normals: &[[f32; 3]], colors: &[[u8; 3]]) -> Result<()> {
        if normals.len() != points.len() || colors.len() != points.len() {
            return Err(Error::Output {
                path: self.path.clone(),
                msg: format!(
                    "{} points but {} normals and {} colours",
                    points.len(),
                    normals.len(),
                    colors.len()
                ),
            });
        }
        let body = self.body.as_mut().ok_or_else(|| Error::Output {
            path: self.path.clone(),
            msg: "the stream was already finished".into(),
        })?;
        write_vertices(body, self.format, points, normals, colors)
            .map_err(|e| Error::io(&self.body_path, e))?;
        self.count += points.len();
        Ok(())
    }

    /// Points written so far.
    pub fn len(&self) -> usize {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Write the destination (header, then the body) atomically; returns the point count.
    pub fn finish(mut self) -> Result<usize> {
        let body = self.body.take().ok_or_else(|| Error::Output {
            path: self.path.clone(),
            msg: "the stream was already finished".into(),
        })?;
        let mut file = body.into_inner().map_err(|e| Error::io(&self.body_path, e.into_error()))?;
        file.seek(SeekFrom::Start(0)).map_err(|e| Error::io(&self.body_path, e))?;
        let (format, count) = (self.format, self.count);
        write_atomically(&self.path, |w| {
            write_header(w, format, count)?;
            std::io::copy(&mut file, w)?;
            w.flush()
        })?;
        drop(file);
        Ok(count)
    }
}

impl Drop for PlyStream {
    fn drop(&mut self) {
        let _ = fs::remove_file(&self.body_path);
        untrack(&self.body_path);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::ply::write_ply_points;

    #[test]
    fn streamed_ply_equals_written_ply() {
        let dir = tempfile::tempdir().unwrap();
        let points: Vec<[f32; 3]> = (0..1000).map(|i| [i as f32, 0.5 * i as f32, -1.25]).collect();
        let normals: Vec<[f32; 3]> = (0..1000).map(|i| [0.0, (i % 2) as f32, 1.0]).collect();
        let colors: Vec<[u8; 3]> = (0..1000).map(|i| [(i % 256) as u8, 7, 200]).collect();
        for format in [PlyFormat::BinaryLittleEndian, PlyFormat::Ascii] {
            let whole = dir.path().join("whole.ply");
            write_ply_points(&whole, &points, &normals, &colors, format).unwrap();
            let streamed = dir.path().join("streamed.ply");
            let mut s = PlyStream::create(&streamed, format).unwrap();
            for (a, b) in [(0, 10), (10, 10), (10, 600), (600, 1000)] {
                s.write(&points[a..b], &normals[a..b], &colors[a..b]).unwrap();
            }
            assert_eq!(s.finish().unwrap(), 1000);
            assert_eq!(fs::read(&whole).unwrap(), fs::read(&streamed).unwrap());
        }
        // Nothing but the two clouds is left behind; an abandoned stream leaves no file.
        drop(PlyStream::create(dir.path().join("abandoned.ply"), PlyFormat::Ascii).unwrap());
        let mut names: Vec<String> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into())
            .collect();
        names.sort();
        assert_eq!(names, ["streamed.ply", "whole.ply"]);
        assert!(PlyStream::create(dir.path().join("x.ply"), PlyFormat::Ascii)
            .unwrap()
            .write(&points[..2], &normals[..1], &colors[..2])
            .is_err());
    }

    /// The body file is a temporary file of the crate's one naming (so a killed run's body is
    /// removed by the next run) and is listed as in flight while the stream is open.
    #[test]
    fn the_body_is_a_tracked_temp_file() {
        let dir = tempfile::tempdir().unwrap();
        let s = PlyStream::create(dir.path().join("c.ply"), PlyFormat::Ascii).unwrap();
        let name = s.body_path.file_name().unwrap().to_string_lossy().into_owned();
        assert_eq!(crate::io::atomic::temp_owner(&name), Some(std::process::id()), "{name}");
        let body = s.body_path.clone();
        assert!(body.exists() && crate::io::atomic::is_tracked(&body));
        drop(s);
        assert!(!body.exists() && !crate::io::atomic::is_tracked(&body), "untracked on drop");
    }
}
