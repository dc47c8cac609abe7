//! `cdsmvs-run models get NAME`: a published checkpoint downloaded, checked against its pinned
//! SHA-256 and turned into a model set ([`crate::reweight`]) in the user's data folder, with no
//! Python and no torch.
//!
//! A set is built in a hidden staging folder beside its final one (`.NAME.tmp.PID.N`, the
//! naming of [`crate::io::atomic`]) and renamed into place only once it opens as a checked model
//! set, so a failed or killed fetch never replaces or damages a good set already there; the
//! staging folders of processes that no longer run are removed by the next fetch.

pub mod download;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::io::atomic::{temp_owner, temp_path};
use crate::io::models::ModelSet;
use crate::published;
pub use crate::published::{lookup, Published, DEFAULT_BASE_URL, PUBLISHED, TERMS};
use crate::reweight::{self, Source};

#[derive(Debug, thiserror::Error)]
pub enum FetchError {
    #[error("unknown published model {0:?}; choose one of: {names}", names = published::names())]
    UnknownName(String),
    #[error("base URL {0:?} is neither http(s):// nor file://; give e.g. {DEFAULT_BASE_URL} or file:///path/to/a/copy (files at BASE/pretrained/NAME/FILE)")]
    BadUrl(String),
    #[error("{url}: HTTP {status}; check --base-url (files at BASE/pretrained/NAME/FILE)")]
    Http { url: String, status: u16 },
    #[error("{url}: could not download ({msg}); check the network or --base-url")]
    Connect { url: String, msg: String },
    #[error("{url}: the server did not answer ({what}) within {seconds:.0} s; try again later or use a mirror (--base-url)")]
    NoAnswer { url: String, what: String, seconds: f64 },
    #[error("{url}: too slow: {rate:.0} bytes/s over the last {seconds:.0} s, under the minimum of {min_rate} bytes/s; try again later or use a mirror (--base-url)")]
    TooSlow { url: String, rate: f64, min_rate: u64, seconds: f64 },
    #[error("{url}: not finished within the deadline of {seconds:.0} s; try again (or raise --deadline)")]
    Deadline { url: String, seconds: f64 },
    #[error(
        "{url}: {got} of {want} bytes arrived; run the command again (a partial download is never kept)"
    )]
    Truncated { url: String, got: u64, want: u64 },
    #[error("{url}: more than the expected {size} bytes; the server holds another file: point --base-url at a copy of the authors' pretrained/ folder")]
    TooLong { url: String, size: u64 },
    #[error("{url}: SHA-256 {got} is not the pinned {want}; the file is not the published one: use the authors' repository or an unmodified mirror")]
    Checksum { url: String, got: String, want: String },
    #[error("{path}: {msg}")]
    Output { path: PathBuf, msg: String },
    #[error("{0}")]
    Convert(String),
}

impl FetchError {
    pub(crate) fn output(path: &Path, e: std::io::Error) -> Self {
        FetchError::Output {
            path: path.to_path_buf(),
            msg: format!("{e}; choose a writable folder with --dir"),
        }
    }
}

/// How a fetch gives up: an overall deadline per file and a minimum rate over each window.
#[derive(Debug, Clone)]
pub struct FetchOptions {
    /// `BASE` of `BASE/pretrained/NAME/FILE`: `https://`, `http://` or `file://`.
    pub base_url: String,
    pub deadline: Duration,
    /// Bytes per second each `window` must bring (and the longest wait for an answer).
    pub min_rate: u64,
    pub window: Duration,
}

impl Default for FetchOptions {
    fn default() -> Self {
        Self {
            base_url: DEFAULT_BASE_URL.into(),
            deadline: Duration::from_secs(600),
            min_rate: 4096,
            window: Duration::from_secs(30),
        }
    }
}

impl FetchOptions {
    pub fn validate(&self) -> Result<(), FetchError> {
        let b = self.base_url.trim_end_matches('/');
        let scheme_ok =
            ["http://", "https://", "file://"].iter().any(|s| b.starts_with(s) && b.len() > s.len());
        if !scheme_ok {
            return Err(FetchError::BadUrl(self.base_url.clone()));
        }
        if self.deadline.is_zero() || self.window.is_zero() {
            return Err(FetchError::Convert("the deadline and the rate window must be positive".into()));
        }
        Ok(())
    }

    pub fn file_url(&self, name: &str, file: &str) -> String {
        format!("{}/pretrained/{name}/{file}", self.base_url.trim_end_matches('/'))
    }
}

/// What a fetch did.
#[derive(Debug, Clone)]
pub struct Fetched {
    pub dir: PathBuf,
    /// The set was already there and right: nothing was downloaded.
    pub already: bool,
    pub bytes: u64,
    pub seconds: f64,
}

/// The source a good fetched set at `dir` was made from, when it is one of `p`.
fn good_set(dir: &Path, p: &Published) -> bool {
    let Ok(set) = ModelSet::open(dir) else { return false };
    set.source().is_some_and(|s| s.sha256 == p.checkpoint_file().sha256)
}

fn running(pid: u32) -> bool {
    pid == std::process::id()
        || !Path::new("/proc/self").exists()
        || Path::new("/proc").join(pid.to_string()).exists()
}

/// Removes the staging folders (and files) of fetches whose process no longer runs.
pub fn remove_stale_staging(root: &Path) -> Vec<PathBuf> {
    let mut removed = Vec::new();
    let Ok(rd) = std::fs::read_dir(root) else { return removed };
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = temp_owner(&name) else { continue };
        if running(pid) {
            continue;
        }
        let p = e.path();
        let ok = if p.is_dir() && !p.is_symlink() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        };
        if ok.is_ok() {
            removed.push(p);
        }
    }
    removed
}

#[cfg(unix)]
fn set_mode(path: &Path, mode: u32) -> std::io::Result<()> {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode))
}

#[cfg(not(unix))]
fn set_mode(_: &Path, _: u32) -> std::io::Result<()> {
    Ok(())
}

/// Folders 0755, files 0644: a set others on the machine can read.
fn make_readable(dir: &Path) -> Result<(), FetchError> {
    set_mode(dir, 0o755).map_err(|e| FetchError::output(dir, e))?;
    for e in std::fs::read_dir(dir).map_err(|e| FetchError::output(dir, e))?.flatten() {
        set_mode(&e.path(), 0o644).map_err(|err| FetchError::output(&e.path(), err))?;
    }
    Ok(())
}

/// The folder `root` must be (or become) to hold sets: a real folder, not a file or a symlink
/// to one, writable.
fn prepare_root(root: &Path) -> Result<(), FetchError> {
    if root.is_file() {
        return Err(FetchError::Output {
            path: root.into(),
            msg: "is a file, not a folder; choose another --dir".into(),
        });
    }
    std::fs::create_dir_all(root).map_err(|e| FetchError::output(root, e))?;
    Ok(())
}

/// Downloads the published set `name` into `root/NAME` (see the module's notes), re-weighting the
/// graphs of `template` (the installed default set, which holds `recipe.json`). `progress` gets
/// `(file, received, total)` as bytes arrive.
pub fn get(
    name: &str,
    root: &Path,
    template: &Path,
    opts: &FetchOptions,
    progress: &mut dyn FnMut(&str, u64, u64),
) -> Result<Fetched, FetchError> {
    let p = lookup(name).ok_or_else(|| FetchError::UnknownName(name.into()))?;
    opts.validate()?;
    let target = root.join(p.name);
    if target.is_symlink() || target.is_file() {
        return Err(FetchError::Output {
            path: target,
            msg: "is a file or a symbolic link, not a model set folder; remove it or choose another --dir"
                .into(),
        });
    }
    prepare_root(root)?;
    recover_moved_aside(root, &target, p);
    remove_stale_staging(root);
    let start = Instant::now();
    if good_set(&target, p) {
        return Ok(Fetched { dir: target, already: true, bytes: 0, seconds: 0.0 });
    }
    let staging = temp_path(&target);
    // Name what could not be made: the folder itself may exist (`/proc/self`).
    std::fs::create_dir(&staging).map_err(|e| FetchError::Output {
        path: root.to_path_buf(),
        msg: format!("a folder cannot be created in it ({e}); choose a writable folder with --dir"),
    })?;
    let result = build(p, &staging, template, opts, progress);
    let result = result.and_then(|bytes| {
        make_readable(&staging)?;
        swap_in(&staging, &target)?;
        Ok(bytes)
    });
    if staging.exists() {
        let _ = std::fs::remove_dir_all(&staging);
    }
    let bytes = result?;
    Ok(Fetched { dir: target, already: false, bytes, seconds: start.elapsed().as_secs_f64() })
}

/// Downloads and converts into `staging`; returns the bytes downloaded.
fn build(
    p: &Published,
    staging: &Path,
    template: &Path,
    opts: &FetchOptions,
    progress: &mut dyn FnMut(&str, u64, u64),
) -> Result<u64, FetchError> {
    let mut bytes = 0;
    for f in &p.files {
        let url = opts.file_url(p.name, f.name);
        download::download(&url, f, &staging.join(f.name), opts, &mut |got, total| {
            progress(f.name, got, total)
        })?;
        bytes += f.size;
    }
    let ck = staging.join(p.checkpoint);
    let sd = crate::checkpoint::read_network(&ck).map_err(|e| FetchError::Convert(e.to_string()))?;
    let ckpt = p.checkpoint_file();
    let source = Source {
        name: p.name.into(),
        file: p.checkpoint.into(),
        sha256: ckpt.sha256.into(),
        url: Some(opts.file_url(p.name, p.checkpoint)),
        trained_on: p.trained_on.into(),
        terms: TERMS.into(),
    };
    // The checkpoint itself is not kept: the set is what runs.
    std::fs::remove_file(&ck).map_err(|e| FetchError::output(&ck, e))?;
    reweight::write_model_set(&sd, template, staging, &source)
        .map_err(|e| FetchError::Convert(e.to_string()))?;
    ModelSet::open(staging).map_err(|e| FetchError::Convert(e.to_string()))?;
    Ok(bytes)
}

/// A fetch killed between its two renames (see [`swap_in`]) leaves the good set it moved aside
/// under a temporary name and none at `target`: put it back before stale folders are removed.
fn recover_moved_aside(root: &Path, target: &Path, p: &Published) {
    if target.exists() {
        return;
    }
    let Ok(rd) = std::fs::read_dir(root) else { return };
    let prefix = format!(".{}.tmp.", p.name);
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let dead = temp_owner(&name).is_some_and(|pid| !running(pid));
        if dead
            && name.starts_with(&prefix)
            && good_set(&e.path(), p)
            && std::fs::rename(e.path(), target).is_ok()
        {
            return;
        }
    }
}

/// Renames `staging` to `target`; a set already at `target` is moved aside first and removed
/// only once the new one is in place (put back if the rename fails).
fn swap_in(staging: &Path, target: &Path) -> Result<(), FetchError> {
    if !target.exists() {
        return std::fs::rename(staging, target).map_err(|e| FetchError::output(target, e));
    }
    let old = temp_path(target);
    std::fs::rename(target, &old).map_err(|e| FetchError::output(target, e))?;
    if let Err(e) = std::fs::rename(staging, target) {
        let _ = std::fs::rename(&old, target);
        return Err(FetchError::output(target, e));
    }
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

/// The fetched sets under `root`: each folder that opens as a model set, by name.
pub fn list(root: &Path) -> Vec<(String, ModelSet)> {
    let mut out = Vec::new();
    let Ok(rd) = std::fs::read_dir(root) else { return out };
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') {
            continue;
        }
        if let Ok(set) = ModelSet::open(e.path()) {
            out.push((name, set));
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}
