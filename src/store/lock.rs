//! Per-view locks, so that processes sharing a store never estimate the same view at once.
//!
//! A lock is an advisory `flock` on `locks/STEM.lock`. The operating system releases it when
//! the holder exits, however it exits (SIGKILL included), so a killed run never leaves a view
//! locked. Shared folders need a file system with working `flock` (local disks, NFSv4, Lustre
//! and GPFS with locking on); the lock files themselves are empty and stay.

use std::fs::{File, OpenOptions, TryLockError};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// A held lock; dropping it releases the lock.
#[derive(Debug)]
pub struct ViewLock {
    _file: File,
    pub path: PathBuf,
}

fn open(path: &Path) -> Result<File> {
    OpenOptions::new().create(true).truncate(false).write(true).open(path).map_err(|e| Error::io(path, e))
}

/// Take the lock at `path` if nobody holds it (`None`: another process does).
pub fn try_lock(path: &Path) -> Result<Option<ViewLock>> {
    let file = open(path)?;
    match file.try_lock() {
        Ok(()) => Ok(Some(ViewLock { _file: file, path: path.to_path_buf() })),
        Err(TryLockError::WouldBlock) => Ok(None),
        Err(TryLockError::Error(e)) => Err(Error::io(path, e)),
    }
}

/// Wait for the lock at `path`.
pub fn lock(path: &Path) -> Result<ViewLock> {
    let file = open(path)?;
    file.lock().map_err(|e| Error::io(path, e))?;
    Ok(ViewLock { _file: file, path: path.to_path_buf() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_held_lock_excludes_others_until_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("v.lock");
        let held = try_lock(&p).unwrap().expect("free");
        assert!(try_lock(&p).unwrap().is_none(), "a second handle must not get the lock");
        drop(held);
        assert!(try_lock(&p).unwrap().is_some());
        let _again = lock(&p).unwrap();
    }
}
