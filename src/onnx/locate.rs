//! Where ONNX Runtime's library is looked for: an explicit path (the binary passes
//! `--ort-library` or `ORT_DYLIB_PATH`), then the `onnxruntime` pip wheel installed beside the
//! program, then a checkout's project virtualenv, then the usual system library folders (see
//! [`onnxruntime_candidates`]). The caller says where the program is ([`OrtSearch`]): the library
//! reads neither the environment nor the process's own path. OpenVINO's plugin is looked for
//! beside the library found.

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

/// Where a program is installed, for [`find_onnxruntime`].
#[derive(Debug, Clone, Copy, Default)]
pub struct OrtSearch<'a> {
    /// The running executable (the binary passes `std::env::current_exe()`).
    pub exe: Option<&'a Path>,
    /// The working directory (the binary passes `std::env::current_dir()`).
    pub cwd: Option<&'a Path>,
}

/// The system's library folders, searched last.
const SYSTEM_DIRS: [&str; 5] =
    ["/usr/local/lib", "/usr/lib", "/usr/lib/x86_64-linux-gnu", "/usr/lib64", "/opt/onnxruntime/lib"];

/// `onnxruntime/capi` in each Python's `site-packages` and `dist-packages` under `prefix/lib`.
fn wheel_dirs(prefix: &Path) -> Vec<PathBuf> {
    let mut pythons: Vec<PathBuf> = std::fs::read_dir(prefix.join("lib"))
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("python")))
        .collect();
    pythons.sort();
    let mut dirs = Vec::new();
    for py in pythons {
        for packages in ["site-packages", "dist-packages"] {
            dirs.push(py.join(packages).join("onnxruntime").join("capi"));
        }
    }
    dirs
}

/// The folders [`find_onnxruntime`] searches, in order:
/// 1. the `onnxruntime` wheel installed beside the executable,
///    `<exe dir>/../lib/pythonX.Y/{site,dist}-packages/onnxruntime/capi` (pip's `bin/` and `lib/`
///    of one prefix: a virtualenv, `/usr/local`, `~/.local`);
/// 2. `<exe dir>/../lib` (a prefix holding the library, e.g. `cargo install --root PREFIX`);
/// 3. the wheel in a `.venv` of the working directory, of the executable's folder or of one of
///    their parents (a checkout's project virtualenv, `make venv-runtime`);
/// 4. the system's library folders.
pub fn onnxruntime_candidates(search: &OrtSearch<'_>) -> Vec<PathBuf> {
    let mut dirs = Vec::new();
    let bin = search.exe.and_then(Path::parent);
    if let Some(prefix) = bin.and_then(Path::parent) {
        dirs.extend(wheel_dirs(prefix));
        dirs.push(prefix.join("lib"));
    }
    for start in [search.cwd, bin].into_iter().flatten() {
        for anc in start.ancestors() {
            dirs.extend(wheel_dirs(&anc.join(".venv")));
        }
    }
    dirs.extend(SYSTEM_DIRS.iter().map(PathBuf::from));
    let mut seen = std::collections::HashSet::new();
    dirs.retain(|d| seen.insert(d.clone()));
    dirs
}

/// Locate the ONNX Runtime shared library: `explicit` (`--ort-library`, `ORT_DYLIB_PATH`; it
/// must be a file; made absolute), else the first of [`onnxruntime_candidates`] holding the
/// library, else [`Error::Runtime`] naming every folder searched.
pub fn find_onnxruntime(explicit: Option<&Path>, search: &OrtSearch<'_>) -> Result<PathBuf> {
    if let Some(p) = explicit {
        // Absolute first: ONNX Runtime resolves plugin paths derived from it against its own folder.
        let p = std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
        if !p.is_file() {
            // The check says what is there instead (a folder, nothing).
            crate::onnx::library_check::check_onnxruntime_library(&p)?;
            return Err(Error::Runtime(format!("{} does not name a file; {ORT_FIX}", p.display())));
        }
        return Ok(p);
    }
    let dirs = onnxruntime_candidates(search);
    for d in &dirs {
        for name in lib_names() {
            let p = d.join(name);
            if p.is_file() {
                return Ok(p);
            }
        }
    }
    let looked: Vec<String> = dirs.iter().map(|d| d.display().to_string()).collect();
    Err(Error::Runtime(format!(
        "ONNX Runtime {ORT_VERSION} was not found (looked for {} in {}); {ORT_FIX}",
        lib_names().join(", "),
        looked.join(", ")
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_wheel_beside_the_command_comes_before_a_project_venv_and_the_system() {
        let t = tempfile::tempdir().unwrap();
        let prefix = t.path().join("venv");
        let exe = prefix.join("bin/cdsmvs-run");
        let cwd = t.path().join("project/sub");
        let beside = prefix.join("lib/python3.12/site-packages/onnxruntime/capi");
        let project = t.path().join("project/.venv/lib/python3.11/site-packages/onnxruntime/capi");
        for d in [&beside, &project, &cwd] {
            std::fs::create_dir_all(d).unwrap();
        }
        let search = OrtSearch { exe: Some(&exe), cwd: Some(&cwd) };
        let dirs = onnxruntime_candidates(&search);
        let at =
            |d: &Path| dirs.iter().position(|x| x == d).unwrap_or_else(|| panic!("{d:?} not in {dirs:?}"));
        assert!(at(&beside) < at(&prefix.join("lib")));
        assert!(at(&prefix.join("lib")) < at(&project));
        assert!(at(&project) < at(Path::new("/usr/lib")));
        std::fs::write(project.join("libonnxruntime.so.1.31.1"), b"").unwrap();
        if cfg!(target_os = "linux") {
            assert_eq!(find_onnxruntime(None, &search).unwrap(), project.join("libonnxruntime.so.1.31.1"));
            std::fs::write(beside.join("libonnxruntime.so.1.31.1"), b"").unwrap();
            assert_eq!(find_onnxruntime(None, &search).unwrap(), beside.join("libonnxruntime.so.1.31.1"));
        }
        let explicit = t.path().join("mine.so");
        let err = find_onnxruntime(Some(&explicit), &search).unwrap_err().to_string();
        assert!(err.contains("mine.so") && err.contains("pip install onnxruntime"), "{err}");
    }

    #[test]
    fn nothing_found_names_the_folders_searched() {
        let t = tempfile::tempdir().unwrap();
        let exe = t.path().join("a/bin/cdsmvs-run");
        let search = OrtSearch { exe: Some(&exe), cwd: None };
        // The system may have a library; the folder list is what is checked here.
        if let Err(e) = find_onnxruntime(None, &search) {
            let msg = e.to_string();
            assert!(msg.contains(&t.path().join("a/lib").display().to_string()), "{msg}");
            assert!(msg.contains("/usr/lib"), "{msg}");
        }
    }
}
