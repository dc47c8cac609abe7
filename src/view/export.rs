//! The viewer as a static folder: every path of [`super::site`] written under one folder
//! (`index.html`, `viewer.js`, `viewer.css`, `data/...`), each file atomically, so any static web
//! server (`python -m http.server`) serves the same viewer.

use std::path::Path;

use super::{site, Viewer};
use crate::error::{Error, Result};
use crate::io::atomic::write_bytes_atomic;

/// What an export wrote.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExportSummary {
    pub files: usize,
    pub bytes: u64,
}

/// Writes the site of `viewer` into `dir` (created when absent).
pub fn export(viewer: &Viewer, dir: &Path) -> Result<ExportSummary> {
    let mut summary = ExportSummary { files: 0, bytes: 0 };
    for path in site::paths(viewer) {
        let page = site::resolve(viewer, &path)?.ok_or_else(|| Error::Output {
            path: dir.join(&path),
            msg: "the viewer lists this page but has none".into(),
        })?;
        let target = dir.join(&path);
        if let Some(parent) = target.parent() {
            std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        let bytes = page.body.bytes();
        write_bytes_atomic(&target, bytes)?;
        summary.files += 1;
        summary.bytes += bytes.len() as u64;
    }
    Ok(summary)
}
