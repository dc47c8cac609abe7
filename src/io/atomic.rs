//! Atomic file writes with one temporary-file naming scheme for every writer of the crate, and
//! the clean-up of temporary files a killed run left behind.
//!
//! A writer fills `.<name>.tmp.<pid>.<n>` beside the destination `<name>` (`pid` the writing
//! process, `n` a per-process counter), flushes and syncs it, then renames it over the destination.
//! On any error the temporary file is removed, so an output is either complete or absent. A process
//! killed mid-write (SIGKILL, power loss) leaves its temporary file; [`remove_stale_temps`] removes
//! those of processes that no longer run.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use crate::error::{Error, Result};

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// Temporary files being written now, for [`remove_in_flight_temps`].
static IN_FLIGHT: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

fn in_flight() -> std::sync::MutexGuard<'static, Vec<PathBuf>> {
    IN_FLIGHT.lock().unwrap_or_else(|p| p.into_inner())
}

/// Lists `tmp` (a [`temp_path`]) as being written, until [`untrack`].
pub(crate) fn track(tmp: &Path) {
    in_flight().push(tmp.to_path_buf());
}

/// Whether `tmp` is listed by [`track`].
#[cfg(test)]
pub(crate) fn is_tracked(tmp: &Path) -> bool {
    in_flight().iter().any(|p| p == tmp)
}

/// Takes `tmp` off the list of [`track`].
pub(crate) fn untrack(tmp: &Path) {
    let mut list = in_flight();
    if let Some(i) = list.iter().position(|p| p == tmp) {
        list.swap_remove(i);
    }
}

/// Removes the temporary files this process is writing right now: for a process about to end
/// abruptly (the binary's out-of-memory exit), so that it leaves no partial file. Never blocks:
/// when another thread holds the list, nothing is removed (the next run's
/// [`remove_stale_temps`] does it). Returns how many were removed.
pub fn remove_in_flight_temps() -> usize {
    let Ok(list) = IN_FLIGHT.try_lock() else { return 0 };
    list.iter().filter(|p| std::fs::remove_file(p).is_ok()).count()
}

/// [`remove_in_flight_temps`] that waits for the list: for an ordinary thread ending the process
/// (the binary's SIGTERM/SIGINT handler thread), where waiting is safe.
pub fn remove_in_flight_temps_wait() -> usize {
    in_flight().iter().filter(|p| std::fs::remove_file(p).is_ok()).count()
}

/// The temporary file a write of `path` goes through: `.<name>.tmp.<pid>.<n>` in `path`'s folder.
pub fn temp_path(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    path.with_file_name(format!(".{name}.tmp.{}.{n}", std::process::id()))
}

/// The writing process of a file named by [`temp_path`], or `None` for any other name.
pub fn temp_owner(file_name: &str) -> Option<u32> {
    let rest = file_name.strip_prefix('.')?;
    let (head, n) = rest.rsplit_once('.')?;
    let (head, pid) = head.rsplit_once('.')?;
    let stem = head.strip_suffix(".tmp")?;
    if stem.is_empty() || n.is_empty() || !n.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    pid.parse().ok()
}

/// Writes `path` atomically: `write` fills a buffered temporary file in the same folder, which is
/// then flushed, synced and renamed over `path`. On error the temporary file is removed.
pub fn write_atomic<F>(path: &Path, write: F) -> Result<()>
where
    F: FnOnce(&mut BufWriter<File>) -> Result<()>,
{
    if path.file_name().is_none() {
        return Err(Error::Output { path: path.to_path_buf(), msg: "not a file path".into() });
    }
    let tmp = temp_path(path);
    track(&tmp);
    let result = (|| {
        // Errors name the destination: the temporary file is gone when they are read.
        let file = File::create(&tmp).map_err(|e| Error::io(path, e))?;
        let mut w = BufWriter::with_capacity(1 << 20, file);
        write(&mut w)?;
        let file = w.into_inner().map_err(|e| Error::io(path, e.into_error()))?;
        file.sync_all().map_err(|e| Error::io(path, e))?;
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    untrack(&tmp);
    result?;
    // Make the rename durable where the platform allows it; failure here is not an error.
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// [`write_atomic`] for a writer that reports plain I/O errors; they are reported against `path`.
pub fn write_atomic_io<F>(path: &Path, write: F) -> Result<()>
where
    F: FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
{
    write_atomic(path, |w| write(w).map_err(|e| Error::io(path, e)))
}

/// Writes `bytes` to `path` atomically.
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_io(path, |w| w.write_all(bytes))
}

/// Whether process `pid` is running (Linux: `/proc/<pid>` exists). Elsewhere only this process is
/// known to run, and every other writer is taken to run too, so nothing of theirs is removed.
fn running(pid: u32) -> bool {
    if pid == std::process::id() {
        return true;
    }
    if cfg!(target_os = "linux") && Path::new("/proc/self").exists() {
        Path::new("/proc").join(pid.to_string()).exists()
    } else {
        true
    }
}

/// Removes from `dir` the temporary files of [`temp_path`]'s naming whose process no longer runs
/// (left by a run that was killed mid-write), with a warning naming each. Other files, and those
/// of running writers, are left alone. A missing folder has nothing to remove. Returns the files
/// removed.
pub fn remove_stale_temps(dir: &Path) -> Result<Vec<PathBuf>> {
    remove_stale_temps_of(dir, None)
}

/// [`remove_stale_temps`] limited to the temporary files of the output named `target` (a file
/// name in `dir`) when it is given.
pub fn remove_stale_temps_of(dir: &Path, target: Option<&str>) -> Result<Vec<PathBuf>> {
    let prefix = target.map(|t| format!(".{t}.tmp."));
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(Error::io(dir, e)),
    };
    let mut removed = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if prefix.as_deref().is_some_and(|p| !name.starts_with(p)) {
            continue;
        }
        let Some(pid) = temp_owner(name) else { continue };
        if running(pid) || !entry.file_type().is_ok_and(|t| t.is_file()) {
            continue;
        }
        let path = entry.path();
        std::fs::remove_file(&path).map_err(|e| Error::io(&path, e))?;
        tracing::warn!(
            "{}: removed a temporary file left by an interrupted run (process {pid})",
            path.display()
        );
        removed.push(path);
    }
    removed.sort();
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temp_names_are_recognised() {
        let t = temp_path(Path::new("/x/0.png"));
        let name = t.file_name().unwrap().to_str().unwrap();
        assert!(name.starts_with(".0.png.tmp."), "{name}");
        assert_eq!(temp_owner(name), Some(std::process::id()));
        assert_eq!(temp_owner(".a.b.tmp.12.3"), Some(12));
        for other in
            ["0.png", ".0.png.tmp.png", ".x.tmp.12", "x.tmp.1.2", ".tmp.1.2", ".a.tmp.1.x", ".a.tmp.p.1"]
        {
            assert_eq!(temp_owner(other), None, "{other}");
        }
    }

    #[test]
    fn write_is_atomic_and_cleans_up() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.bin");
        write_bytes_atomic(&p, b"abc").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"abc");
        let e = write_atomic(&p, |w| {
            w.write_all(b"partial").map_err(|e| Error::io("x", e))?;
            Err(Error::Output { path: p.clone(), msg: "stop".into() })
        })
        .unwrap_err();
        assert!(e.to_string().contains("stop"));
        assert_eq!(std::fs::read(&p).unwrap(), b"abc", "the old file stays");
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }

    #[test]
    fn stale_temps_of_dead_processes_go() {
        let dir = tempfile::tempdir().unwrap();
        // A pid far above Linux's default pid_max.
        let dead = dir.path().join(".3.pfm.tmp.999999999.0");
        let live = dir.path().join(format!(".3.pfm.tmp.{}.7", std::process::id()));
        let other = dir.path().join("3.pfm");
        for p in [&dead, &live, &other] {
            std::fs::write(p, b"x").unwrap();
        }
        let removed = remove_stale_temps(dir.path()).unwrap();
        if cfg!(target_os = "linux") {
            assert_eq!(removed, vec![dead.clone()]);
            assert!(!dead.exists());
        }
        assert!(live.exists() && other.exists());
        assert!(remove_stale_temps(&dir.path().join("missing")).unwrap().is_empty());
    }
}
