//! Output paths checked before any work: a run that cannot write its results should say so
//! before it spends minutes on depth maps. Each check also removes the temporary files of our
//! naming ([`crate::io::atomic`]) an interrupted earlier run left where this one writes.

use std::fs::OpenOptions;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::io::atomic::{remove_stale_temps, remove_stale_temps_of, temp_path};

fn refuse(option: &str, path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::Output { path: path.to_path_buf(), msg: format!("{option}: {msg}") }
}

/// Creates and removes a temporary file in `dir`, to learn whether files can be created there.
fn probe(option: &str, dir: &Path, target: &Path) -> Result<()> {
    let tmp = temp_path(&dir.join(".cdsmvs-write-check"));
    match OpenOptions::new().write(true).create_new(true).open(&tmp) {
        Ok(f) => {
            drop(f);
            let _ = std::fs::remove_file(&tmp);
            Ok(())
        }
        Err(e) => Err(refuse(option, target, format!("files cannot be created in {}: {e}", dir.display()))),
    }
}

/// The nearest folder of `path` (itself included) that exists.
fn existing_ancestor(path: &Path) -> PathBuf {
    let mut p = path;
    loop {
        if p.as_os_str().is_empty() {
            return PathBuf::from(".");
        }
        if p.exists() {
            return p.to_path_buf();
        }
        match p.parent() {
            Some(q) => p = q,
            None => return PathBuf::from("."),
        }
    }
}

/// Checks an output file (`option` names it in the error, e.g. `--out`): not a folder, in an
/// existing folder where files can be created. Stale temporary files of it are removed.
pub fn check_output_file(option: &str, path: &Path) -> Result<()> {
    if path.file_name().is_none() {
        return Err(refuse(option, path, "not a file name"));
    }
    if path.is_dir() {
        return Err(refuse(
            option,
            path,
            format!("is a folder; name a file, e.g. {}", path.join("fused.ply").display()),
        ));
    }
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    if !dir.is_dir() {
        let what = if dir.exists() { "is not a folder" } else { "does not exist" };
        return Err(refuse(option, path, format!("{} {what}; create it first", dir.display())));
    }
    if path.exists() {
        OpenOptions::new()
            .append(true)
            .open(path)
            .map_err(|e| refuse(option, path, format!("exists and cannot be replaced: {e}")))?;
    }
    probe(option, &dir, path)?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    remove_stale_temps_of(&dir, Some(&name))?;
    Ok(())
}

/// Checks an output folder (`option` names it): a folder, or a path whose nearest existing
/// ancestor is a folder where files can be created (the folder is not created here). Stale
/// temporary files in it and its subfolders (two levels: a COLMAP workspace's `stereo/depth_maps`)
/// are removed. Returns how many were.
pub fn check_output_dir(option: &str, path: &Path) -> Result<usize> {
    if path.exists() && !path.is_dir() {
        return Err(refuse(option, path, "exists and is not a folder"));
    }
    let base = existing_ancestor(path);
    if !base.is_dir() {
        return Err(refuse(option, path, format!("{} is not a folder", base.display())));
    }
    probe(option, &base, path)?;
    if !path.is_dir() {
        return Ok(0);
    }
    let mut removed = 0;
    let mut dirs = vec![(path.to_path_buf(), 0)];
    while let Some((d, depth)) = dirs.pop() {
        removed += remove_stale_temps(&d)?.len();
        if depth < 2 {
            let entries = std::fs::read_dir(&d).map_err(|e| Error::io(&d, e))?;
            for e in entries.flatten() {
                if e.file_type().is_ok_and(|t| t.is_dir()) {
                    dirs.push((e.path(), depth + 1));
                }
            }
        }
    }
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_files() {
        let dir = tempfile::tempdir().unwrap();
        check_output_file("--out", &dir.path().join("a.ply")).unwrap();
        let e = check_output_file("--out", dir.path()).unwrap_err().to_string();
        assert!(e.contains("--out: is a folder"), "{e}");
        let e = check_output_file("--out", &dir.path().join("no/a.ply")).unwrap_err().to_string();
        assert!(e.contains("does not exist"), "{e}");
        if Path::new("/proc/self").exists() {
            let e = check_output_file("--out", Path::new("/proc/x.ply")).unwrap_err().to_string();
            assert!(e.contains("files cannot be created in /proc"), "{e}");
        }
        // Nothing is left by the checks.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn output_dirs() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(check_output_dir("--depth-dir", &dir.path().join("a/b")).unwrap(), 0);
        assert!(!dir.path().join("a").exists(), "not created");
        let f = dir.path().join("f");
        std::fs::write(&f, b"").unwrap();
        let e = check_output_dir("--depth-dir", &f).unwrap_err().to_string();
        assert!(e.contains("not a folder"), "{e}");
        let e = check_output_dir("--depth-dir", &f.join("sub")).unwrap_err().to_string();
        assert!(e.contains("not a folder"), "{e}");
        let deep = dir.path().join("ws/stereo/depth_maps");
        std::fs::create_dir_all(&deep).unwrap();
        std::fs::write(deep.join(".0.png.geometric.bin.tmp.999999999.3"), b"x").unwrap();
        std::fs::write(dir.path().join("ws/.0.png.tmp.999999999.0"), b"x").unwrap();
        if cfg!(target_os = "linux") {
            assert_eq!(check_output_dir("--colmap-workspace", &dir.path().join("ws")).unwrap(), 2);
            assert_eq!(std::fs::read_dir(&deep).unwrap().count(), 0);
        }
    }
}
