//! Where ONNX Runtime's library is looked for: an explicit path (the binary passes
//! `--ort-library` or `ORT_DYLIB_PATH`), then the project's virtualenv (`onnxruntime` pip wheel),
//! then the usual system library folders. OpenVINO's plugin is looked for beside it.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::onnx::library_check::{ORT_FIX, ORT_VERSION};

fn lib_names() -> &'static [&'static str] {
    if cfg!(target_os = "macos") {
        &["libonnxruntime.dylib", "libonnxruntime.1.31.1.dylib"]
    } else if cfg!(windows) {
        &["onnxruntime.dll"]
    } else {
        &["libonnxruntime.so.1.31.1", "libonnxruntime.so.1", "libonnxruntime.so"]
    }
}

/// `site-packages/onnxruntime/capi/<lib>` inside a virtualenv folder.
fn in_venv(venv: &Path) -> Option<PathBuf> {
    let lib = venv.join("lib");
    let entries = std::fs::read_dir(&lib).ok()?;
    let mut pythons: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("python")))
        .collect();
    pythons.sort();
    for py in pythons {
        let capi = py.join("site-packages").join("onnxruntime").join("capi");
        for name in lib_names() {
            let p = capi.join(name);
            if p.is_file() {
                return Some(p);
            }
        }
    }
    None
}

/// Folders whose `.venv` counts as "the project's virtualenv": the working directory, the
/// executable's folder and their ancestors, and this crate's source folder.
pub(crate) fn venv_candidates() -> Vec<PathBuf> {
    let mut roots: Vec<PathBuf> = Vec::new();
    let mut starts = Vec::new();
    if let Ok(cwd) = std::env::current_dir() {
        starts.push(cwd);
    }
    if let Ok(exe) = std::env::current_exe() {
        if let Some(dir) = exe.parent() {
            starts.push(dir.to_path_buf());
        }
    }
    starts.push(PathBuf::from(env!("CARGO_MANIFEST_DIR")));
    for s in starts {
        for anc in s.ancestors() {
            roots.push(anc.join(".venv"));
        }
    }
    roots
}

/// Locate the ONNX Runtime shared library: `explicit` (which must be a file; made absolute), else the
/// project's virtualenv (`.venv` in the working directory, the executable's folder, their
/// ancestors or this crate's source folder), else the system library folders.
pub fn find_onnxruntime(explicit: Option<&Path>) -> Result<PathBuf> {
    if let Some(p) = explicit {
        // Absolute first: ONNX Runtime resolves plugin paths derived from it against its own folder.
        let p = std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
        return if p.is_file() {
            Ok(p)
        } else {
            Err(Error::Runtime(format!("{} does not name a file; {ORT_FIX}", p.display())))
        };
    }
    for venv in venv_candidates() {
        if let Some(p) = in_venv(&venv) {
            return Ok(p);
        }
    }
    let dirs =
        ["/usr/local/lib", "/usr/lib", "/usr/lib/x86_64-linux-gnu", "/usr/lib64", "/opt/onnxruntime/lib"];
    for d in dirs {
        for name in lib_names() {
            let p = Path::new(d).join(name);
            if p.is_file() {
                return Ok(p);
            }
        }
    }
    Err(Error::Runtime(format!("ONNX Runtime {ORT_VERSION} was not found; {ORT_FIX}")))
}
