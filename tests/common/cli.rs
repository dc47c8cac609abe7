//! Running the real `cdsmvs-run` from the reliability tests: the binary, the example scene, a
//! copy of it, and the checks every hostile case makes (a clean failure, no temporary file left).
//! Included with `#[path]` by the tests that use it.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The path of the binary built with these tests; `CDSMVS_RUN` runs them against another build
/// (an older one, to see which cases it fails).
pub fn bin_path() -> PathBuf {
    std::env::var_os("CDSMVS_RUN").map_or_else(|| env!("CARGO_BIN_EXE_cdsmvs-run").into(), PathBuf::from)
}

pub fn bin() -> Command {
    Command::new(bin_path())
}

pub fn example() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/synthetic")
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Checks that a finished run failed cleanly (an exit code, not a signal; one `error:` line; no
/// panic); returns its stderr.
pub fn failed_cleanly(o: &Output) -> String {
    let err = stderr(o);
    assert!(
        o.status.code().is_some_and(|c| c != 0),
        "expected an exit code != 0, got {:?}:\n{err}",
        o.status
    );
    assert!(!err.contains("panicked"), "panic:\n{err}");
    assert_eq!(err.lines().filter(|l| l.starts_with("error:")).count(), 1, "expected one error line:\n{err}");
    err
}

/// Runs and checks a clean failure ([`failed_cleanly`]); returns stderr.
pub fn fails(cmd: &mut Command) -> String {
    failed_cleanly(&cmd.output().expect("run cdsmvs-run"))
}

/// Runs and checks success; returns stderr.
pub fn ok(cmd: &mut Command) -> String {
    let o = cmd.output().expect("run cdsmvs-run");
    assert!(o.status.success(), "failed:\n{}", stderr(&o));
    stderr(&o)
}

/// Every file under `dir`, recursively, sorted.
pub fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else { continue };
        for e in entries.flatten() {
            if e.file_type().is_ok_and(|t| t.is_dir()) {
                todo.push(e.path());
            } else {
                out.push(e.path());
            }
        }
    }
    out.sort();
    out
}

pub fn assert_no_temp_files(dir: &Path) {
    let temps: Vec<PathBuf> = files(dir)
        .into_iter()
        .filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().contains(".tmp")))
        .collect();
    assert!(temps.is_empty(), "temporary files left: {temps:?}");
}

/// A copy of the example scene (its first `n` views) in `dir/scene`.
pub fn scene_copy(dir: &Path, n: usize) -> PathBuf {
    let s = dir.join("scene");
    for sub in ["images", "cams"] {
        std::fs::create_dir_all(s.join(sub)).unwrap();
    }
    for i in 0..n {
        let name = format!("{i:08}");
        std::fs::copy(example().join(format!("images/{name}.jpg")), s.join(format!("images/{name}.jpg")))
            .unwrap();
        std::fs::copy(example().join(format!("cams/{name}_cam.txt")), s.join(format!("cams/{name}_cam.txt")))
            .unwrap();
    }
    s
}
