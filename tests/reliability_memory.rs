//! Issue 34, item 8 on the command line: under any address-space limit (`ulimit -v`) a run ends
//! in its complete outputs or in one `error: out of memory` line (exit status 1, no signal),
//! with no temporary file and the earlier output left as it was. The library's allocations of
//! resizing, of the estimate's outputs, of fusion and of the store's reads are fallible and name
//! what was refused; the Python side of the same item is
//! bindings/python/tests/test_reliability_memory.py, the library's readers and writers
//! tests/reliability_memory_lib.rs.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

#[path = "common/cli.rs"]
mod cli;
use cli::{assert_no_temp_files, bin, bin_path, example, failed_cleanly, ok};

/// The binary under an address-space limit of `mib` MiB.
fn limited(mib: u64) -> Command {
    let mut c = Command::new("bash");
    c.arg("-c").arg(format!("ulimit -v {}; exec \"$0\" \"$@\"", mib << 10)).arg(bin_path());
    c
}

/// What an earlier run left at the output path: kept, byte for byte, by a run that fails.
const EARLIER: &[u8] = b"an earlier cloud\n";

/// Checks one limited run: a complete PLY, or one clean out-of-memory error with the earlier
/// output kept and no temporary file. Returns the error line (None: it succeeded).
fn check_run(o: &Output, out: &Path, dir: &Path, what: &str) -> Option<String> {
    assert_no_temp_files(dir);
    if o.status.success() {
        let ply = std::fs::read(out).unwrap();
        let head = String::from_utf8_lossy(&ply[..ply.len().min(400)]).into_owned();
        let n: usize = head
            .lines()
            .find_map(|l| l.strip_prefix("element vertex "))
            .and_then(|v| v.trim().parse().ok())
            .unwrap_or_else(|| panic!("{what}: not a PLY: {head}"));
        assert!(n > 0, "{what}: an empty cloud");
        return None;
    }
    let err = failed_cleanly(o);
    assert_eq!(o.status.code(), Some(1), "{what}: {err}");
    let line = err.lines().find(|l| l.starts_with("error:")).unwrap().to_string();
    assert!(
        line.starts_with("error: out of memory") || line.contains("would need about"),
        "{what}: not a memory error: {err}"
    );
    assert_eq!(std::fs::read(out).unwrap(), EARLIER, "{what}: the earlier output was changed");
    Some(line)
}

/// A store of the example's views at 640x512 (each view's depth, confidences and colours).
fn store(dir: &Path) -> PathBuf {
    let work = dir.join("work");
    ok(bin().arg("estimate").arg(example()).arg("--work").arg(&work).args([
        "--size",
        "640x512",
        "--views",
        "3",
        "--threads",
        "2",
        "-q",
    ]));
    work
}

/// `fuse` from a store under limits from 20 to 200 MiB, streaming and `--all-views`: each run
/// ends in a cloud or the named error, and some limits land in the library's fusion itself
/// (its copy of a depth map, the packed texels, the used-marks, the points), which names what
/// it was allocating. Before the fix those were "an allocation of N MiB failed", naming nothing.
#[cfg(target_os = "linux")]
#[test]
fn fusion_under_address_limits_ends_in_a_cloud_or_a_named_error() {
    let tmp = tempfile::tempdir().unwrap();
    let work = store(tmp.path());
    let out = tmp.path().join("o.ply");
    let mut named = Vec::new();
    let mut reads = Vec::new();
    let mut outcomes = Vec::new();
    for mode in [None, Some("--all-views")] {
        for mib in (20..=200).step_by(10) {
            std::fs::write(&out, EARLIER).unwrap();
            let mut cmd = limited(mib);
            cmd.arg("fuse").arg(example()).arg("--work").arg(&work).arg("--out").arg(&out);
            cmd.args(["--threads", "1", "-q", "--num-consistent", "1"]).args(mode);
            let o = cmd.output().unwrap();
            let what = format!("fuse {mode:?} at {mib} MiB");
            let line = check_run(&o, &out, tmp.path(), &what);
            if let Some(l) = &line {
                if ["fusing", "the used-marks", "the fused cloud"].iter().any(|s| l.contains(s)) {
                    named.push(format!("{what}: {l}"));
                }
                // The store's reads: a file (`reading .../depth/0.pfm (1310734 bytes)`), its
                // depth map, a confidence resized, the colours decoded.
                if [".pfm (", "resized to", "_colors.png needs"].iter().any(|s| l.contains(s)) {
                    reads.push(format!("{what}: {l}"));
                }
            }
            outcomes.push(line.is_none());
        }
    }
    assert!(outcomes.iter().any(|&s| s) && outcomes.iter().any(|&s| !s), "{outcomes:?}");
    assert!(!named.is_empty(), "no limit landed in fusion's named allocations");
    // Before the store's reads were fallible, these limits ended in "an allocation of 2 MiB failed".
    assert!(!reads.is_empty(), "no limit landed in the store's named reads");
    let last = ok(bin().arg("fuse").arg(example()).arg("--work").arg(&work).arg("--out").arg(&out).arg("-q"));
    assert!(!last.contains("error"), "{last}");
}

/// The one-shot run (resizing the 640x512 images to 320x256, the estimates and their outputs,
/// fusion) under limits around what it needs: refused at load by the memory check where the
/// limit is below its estimate, else a cloud or the named error, never a signal.
#[cfg(target_os = "linux")]
#[test]
fn one_shot_runs_under_address_limits_end_in_a_cloud_or_a_named_error() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("o.ply");
    let mut outcomes = Vec::new();
    for mib in [120u64, 250, 330, 340, 350, 380] {
        std::fs::write(&out, EARLIER).unwrap();
        let o = limited(mib)
            .arg(example())
            .args(["--size", "320x256", "--views", "3", "--refs", "0,1,2", "--threads", "1", "-q", "--out"])
            .arg(&out)
            .output()
            .unwrap();
        let line = check_run(&o, &out, tmp.path(), &format!("one-shot at {mib} MiB"));
        outcomes.push((mib, line.unwrap_or_else(|| "ok".into())));
    }
    assert!(outcomes[0].1.contains("would need about"), "{outcomes:?}");
    assert_eq!(outcomes.last().unwrap().1, "ok", "{outcomes:?}");
}

/// `fuse --part 0/N` and `--merge N` with an absurd N: a named error before any work. The plan
/// held a cut per part: `--part 0/99999999999` was `out of memory: an allocation of 762940 MiB
/// failed`, naming nothing.
/// `cdsmvs-run fuse` of the example's store `work` into `out`.
fn fuse(work: &Path, out: &Path) -> Command {
    let mut cmd = bin();
    cmd.arg("fuse").arg(example()).arg("--work").arg(work).arg("--out").arg(out);
    cmd
}

#[test]
fn absurd_part_counts_are_named_errors_not_allocations() {
    let tmp = tempfile::tempdir().unwrap();
    let work = store(tmp.path());
    let out = tmp.path().join("o.ply");
    for args in [&["--part", "0/99999999999"][..], &["--merge", "99999999999"], &["--part", "3/65537"]] {
        let o = fuse(&work, &out).args(args).arg("-q").output().unwrap();
        let err = failed_cleanly(&o);
        assert!(err.contains("--part") && err.contains("N must be at most 65536"), "{args:?}: {err}");
        assert!(!err.contains("out of memory"), "{args:?}: {err}");
        assert!(!out.exists(), "{args:?}");
    }
    // The largest N is accepted (and fuses a part: most parts of a small scene are empty).
    ok(fuse(&work, &out).args(["--part", "0/65536", "-q"]));
    assert!(out.exists());
}
