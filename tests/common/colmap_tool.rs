//! Running the real `colmap` (apt, 3.8 CPU) from tests: found on PATH or skipped with a reason
//! (a failure under `CI=true`). Included with `#[path]` by the tests that use it.
#![allow(dead_code)]

use std::path::Path;
use std::process::Command;

/// `None` (with a one-line reason) when the test cannot run here; a failure under `CI=true`.
pub fn skip(reason: &str) -> Option<()> {
    if std::env::var("CI").as_deref() == Ok("true") {
        panic!("{reason} (CI=true requires it)");
    }
    eprintln!("skipping: {reason}");
    None
}

/// `Some(())` when `colmap` runs here, else a skip.
pub fn require_colmap() -> Option<()> {
    let ok = Command::new("colmap").arg("help").output().is_ok_and(|o| o.status.success());
    if ok {
        Some(())
    } else {
        skip("`colmap` is not on PATH (apt-get install colmap)")
    }
}

/// Runs `colmap ARGS` headless, its output kept in `log`; panics with the output's tail on failure.
pub fn run_colmap(args: &[&str], log: &Path) {
    colmap_output(args, Some(log));
}

/// Runs `colmap ARGS` headless and returns its stdout and stderr (kept in `log` too, when given,
/// before the check); panics with the output's tail on failure.
pub fn colmap_output(args: &[&str], log: Option<&Path>) -> String {
    let out = Command::new("colmap")
        .args(args)
        .env("QT_QPA_PLATFORM", "offscreen")
        .output()
        .expect("colmap could not be started");
    let text = format!("{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    if let Some(log) = log {
        std::fs::write(log, &text).unwrap();
    }
    assert!(
        out.status.success(),
        "colmap {} failed:\n{}",
        args.join(" "),
        &text[text.len().saturating_sub(3000)..]
    );
    text
}
