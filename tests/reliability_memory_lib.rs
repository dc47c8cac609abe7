//! Issue 34, item 8, in the library as an embedder calls it: the allocations proportional to an
//! image, a depth map or a file outside the engine's buffers (the ONNX backend's halved input,
//! the normals, the PFM, COLMAP-array and PLY readers, the EXR and PNG writers) end in
//! `Error::OutOfMemory` naming what was refused, never in an abort, when the process is near its
//! address-space limit.
//!
//! Each case runs in a child process of its own (this test binary, one `#[ignore]`d `child_*`
//! test) that prepares its input, sets `RLIMIT_AS` a few MiB above what it maps already, calls
//! the library and prints the outcome. The child uses Rust's default allocator, as a Python process does:
//! before the fix each of these allocations aborted it (SIGABRT, `memory allocation of N bytes
//! failed`).

#![cfg(target_os = "linux")]

use std::path::Path;
use std::process::Command;

use cdsmvs::error::Error;
use ndarray::{Array2, Array3};

const MIB: u64 = 1 << 20;

/// Bytes this process maps now (`VmSize`).
fn mapped() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let kb: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmSize:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap();
    kb << 10
}

/// Lets this process map `margin` bytes more than it maps now (the hard limit is kept).
fn limit(margin: u64) {
    let mut r = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit and setrlimit read and write one struct rlimit.
    unsafe {
        assert_eq!(libc::getrlimit(libc::RLIMIT_AS, &mut r), 0);
        r.rlim_cur = (mapped() + margin).min(r.rlim_max);
        assert_eq!(libc::setrlimit(libc::RLIMIT_AS, &r), 0);
    }
}

/// Gives the soft limit back (up to the hard one).
fn unlimit() {
    let mut r = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: as in `limit`.
    unsafe {
        assert_eq!(libc::getrlimit(libc::RLIMIT_AS, &mut r), 0);
        r.rlim_cur = r.rlim_max;
        assert_eq!(libc::setrlimit(libc::RLIMIT_AS, &r), 0);
    }
}

/// Runs `call` with `margin` bytes left and prints `LABEL ok` or `LABEL Variant | message`.
fn attempt<T>(label: &str, margin: u64, call: impl FnOnce() -> cdsmvs::error::Result<T>) {
    limit(margin);
    let r = call();
    unlimit();
    match r {
        Ok(_) => println!("@{label} ok"),
        Err(e @ Error::OutOfMemory(_)) => println!("@{label} OutOfMemory | {e}"),
        Err(e) => println!("@{label} other | {e}"),
    }
}

/// Runs the ignored test `name` in a child and returns its `@` lines, or how it ended when it
/// did not exit 0 (a signal, SIGABRT, is the failure this file is about).
fn run_child(name: &str) -> Result<Vec<String>, String> {
    // One malloc arena, as a Python process's main thread has: a thread's own arena reserves
    // 64 MiB of address space up front, from which it would serve a block the limit refuses.
    let o = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", name, "--ignored", "--nocapture", "--test-threads", "1"])
        .env("GLIBC_TUNABLES", "glibc.malloc.arena_max=1")
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    if !o.status.success() {
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        let tail: String = err.lines().rev().take(3).collect::<Vec<_>>().join(" / ");
        return Err(format!("{name} ended with {:?}: {tail}", o.status));
    }
    // The first line follows libtest's `test NAME ... `.
    Ok(out.lines().filter_map(|l| l.split_once('@')).map(|(_, l)| l.to_string()).collect())
}

/// Runs each `(child, label, wanted)`: the child must print `label OutOfMemory | out of memory:
/// ...` containing each of `wanted` (`label other | ...` where `wanted` starts with "other");
/// every case that does not is listed in the failure.
fn check_cases(cases: &[(&str, &str, &[&str])]) {
    let mut failed = Vec::new();
    for (child, label, wanted) in cases {
        let lines = match run_child(child) {
            Ok(l) => l,
            Err(e) => {
                failed.push(e);
                continue;
            }
        };
        let Some(line) = lines.iter().find(|l| l.starts_with(&format!("{label} "))) else {
            failed.push(format!("{child}: no outcome for {label}: {lines:?}"));
            continue;
        };
        let (kind, says) = match wanted.first() {
            Some(&"other") => ("other | ", &wanted[1..]),
            _ => ("OutOfMemory | out of memory: ", &wanted[..]),
        };
        if !line.starts_with(&format!("{label} {kind}")) || !says.iter().all(|s| line.contains(s)) {
            failed.push(format!("{child}: {line} (wanted {kind}{says:?})"));
        }
        for l in lines.iter().filter(|l| l.starts_with("after ")) {
            if !l.ends_with(" ok") && !l.ends_with("[]") {
                failed.push(format!("{child}: {l}"));
            }
        }
    }
    assert!(failed.is_empty(), "{} case(s) failed:\n{}", failed.len(), failed.join("\n"));
}

/// Starts rayon's pool before any limit (its threads' stacks are mapped once), and fixes glibc's
/// mmap threshold at 128 KiB: large blocks are then mapped and unmapped each time, as in a
/// process that has not freed one of that size yet (glibc raises the threshold to the largest
/// block freed, then serves the next from its heap, already mapped, and no limit is reached).
fn warm_rayon() {
    #[cfg(target_env = "gnu")]
    // SAFETY: mallopt only changes the allocator's parameters.
    unsafe {
        assert_eq!(libc::mallopt(libc::M_MMAP_THRESHOLD, 128 << 10), 1);
    }
    use rayon::prelude::*;
    let s: u64 = (0..1000u64).into_par_iter().sum();
    assert_eq!(s, 499_500);
}

fn big_depth(h: usize, w: usize) -> Array2<f32> {
    Array2::from_shape_fn((h, w), |(y, x)| 500.0 + ((y * 7 + x * 3) % 97) as f32)
}

/// A 2048x2048 depth map (16 MiB of floats) and a folder for the files of one case.
fn setup() -> (tempfile::TempDir, Array2<f32>) {
    warm_rayon();
    (tempfile::tempdir().unwrap(), big_depth(2048, 2048))
}

/// Prints the files a refused write left in `dir` besides `keep` (none: `after files []`).
fn left_files(dir: &Path, keep: &[&str]) {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| !keep.contains(&n.as_str()))
        .collect();
    names.sort();
    println!("@after files {names:?}");
}

use cdsmvs::io::depth_maps as dm;

#[test]
#[ignore = "a child of depth_maps_read_and_written_near_the_limit_are_named_errors"]
fn child_read_pfm() {
    let (tmp, depth) = setup();
    let pfm = tmp.path().join("big.pfm");
    dm::write_pfm(&pfm, depth.view()).unwrap();
    attempt("read_pfm", 4 * MIB, || dm::read_pfm(&pfm));
    attempt("after read_pfm unlimited", 1 << 40, || dm::read_pfm(&pfm).map(|d| assert_eq!(d, depth)));
}

#[test]
#[ignore = "a child of depth_maps_read_and_written_near_the_limit_are_named_errors"]
fn child_parse_pfm() {
    let (tmp, depth) = setup();
    let pfm = tmp.path().join("big.pfm");
    dm::write_pfm(&pfm, depth.view()).unwrap();
    let bytes = std::fs::read(&pfm).unwrap();
    attempt("parse_pfm", 4 * MIB, || dm::parse_pfm(&bytes, &pfm));
}

#[test]
#[ignore = "a child of depth_maps_read_and_written_near_the_limit_are_named_errors"]
fn child_write_exr() {
    let (tmp, depth) = setup();
    let exr = tmp.path().join("big.exr");
    attempt("write_exr", 4 * MIB, || dm::write_exr(&exr, depth.view(), dm::ExrChannel::Z));
    left_files(tmp.path(), &[]);
}

#[test]
#[ignore = "a child of depth_maps_read_and_written_near_the_limit_are_named_errors"]
fn child_write_depth_png16() {
    let (tmp, depth) = setup();
    let png = tmp.path().join("big16.png");
    attempt("write_depth_png16", 2 * MIB, || dm::write_depth_png16(&png, depth.view(), 1.0));
    left_files(tmp.path(), &[]);
}

#[test]
#[ignore = "a child of depth_maps_read_and_written_near_the_limit_are_named_errors"]
fn child_write_depth_colour_png() {
    let (tmp, depth) = setup();
    let png = tmp.path().join("colour.png");
    attempt("write_depth_colour_png", 4 * MIB, || {
        dm::write_depth_colour_png(&png, depth.view(), Some((500.0, 600.0)))
    });
    left_files(tmp.path(), &[]);
}

#[test]
#[ignore = "a child of depth_maps_read_and_written_near_the_limit_are_named_errors"]
fn child_colourise_depth() {
    let (_tmp, depth) = setup();
    attempt("colourise_depth", 4 * MIB, || dm::colourise_depth(depth.view(), None));
}

#[test]
#[ignore = "a child of depth_maps_read_and_written_near_the_limit_are_named_errors"]
fn child_write_confidence_png() {
    let (tmp, depth) = setup();
    let conf = depth.mapv(|d| d / 1000.0);
    let png = tmp.path().join("conf.png");
    attempt("write_confidence_png", 2 * MIB, || dm::write_confidence_png(&png, conf.view()));
    left_files(tmp.path(), &[]);
}

/// PFM reading and the depth-map writers near the limit: the named error, no file left, and the
/// same read succeeds with the memory back.
#[test]
fn depth_maps_read_and_written_near_the_limit_are_named_errors() {
    check_cases(&[
        ("child_read_pfm", "read_pfm", &["reading ", "big.pfm (16777232 bytes) needs about 17 MiB"]),
        (
            "child_parse_pfm",
            "parse_pfm",
            &["reading the depth map ", "big.pfm (2048x2048) needs about 16 MiB"],
        ),
        (
            "child_write_exr",
            "write_exr",
            &["writing ", "big.exr: a copy of the 2048x2048 depth map needs about 16 MiB"],
        ),
        (
            "child_write_depth_png16",
            "write_depth_png16",
            &["big16.png: its 2048x2048 16-bit pixels needs about 8 MiB"],
        ),
        (
            "child_write_depth_colour_png",
            "write_depth_colour_png",
            &["colour.png: colouring a 2048x2048 depth map: its RGB image needs about 12 MiB"],
        ),
        (
            "child_colourise_depth",
            "colourise_depth",
            &["its 4194304 valid depths, sorted needs about 16 MiB"],
        ),
        (
            "child_write_confidence_png",
            "write_confidence_png",
            &["conf.png: its 2048x2048 pixels needs about 4 MiB"],
        ),
    ]);
}

#[test]
#[ignore = "a child of normals_halving_and_readers_near_the_limit_are_named_errors"]
fn child_normals() {
    use nalgebra::{Matrix3, Matrix4};
    let (_tmp, depth) = setup();
    let k = Matrix3::new(1000.0, 0.0, 1024.0, 0.0, 1000.0, 1024.0, 0.0, 0.0, 1.0);
    let camera = cdsmvs::geometry::camera::Camera::new(k, Matrix4::identity());
    attempt("normals", 8 * MIB, || cdsmvs::geometry::normals::estimate_normals(&camera, &depth));
    attempt("after normals unlimited", 1 << 40, || {
        cdsmvs::geometry::normals::estimate_normals(&camera, &depth)
    });
}

#[test]
#[ignore = "a child of normals_halving_and_readers_near_the_limit_are_named_errors"]
fn child_downsample() {
    warm_rayon();
    let image = Array3::<f32>::from_elem((3, 2048, 2048), 0.5); // 48 MiB; halved 12 MiB
    attempt("downsample_nearest2", 4 * MIB, || cdsmvs::io::images::downsample_nearest2(&image));
}

#[test]
#[ignore = "a child of normals_halving_and_readers_near_the_limit_are_named_errors"]
fn child_read_colmap_array() {
    let (tmp, depth) = setup();
    let bin = tmp.path().join("d.geometric.bin");
    let flat: Vec<f32> = depth.iter().copied().collect();
    cdsmvs::io::colmap_workspace::write_colmap_array(&bin, 2048, 2048, 1, &flat).unwrap();
    drop(flat);
    attempt("read_colmap_array", 4 * MIB, || cdsmvs::io::colmap_workspace::read_colmap_array(&bin));
}

#[test]
#[ignore = "a child of normals_halving_and_readers_near_the_limit_are_named_errors"]
fn child_read_ply_false_header() {
    warm_rayon();
    // A PLY whose header claims four billion vertices, in 300 bytes: read as the truncated file
    // it is, without first making room for what the header claims (432 MiB before).
    let tmp = tempfile::tempdir().unwrap();
    let ply = tmp.path().join("claims.ply");
    std::fs::write(
        &ply,
        "ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\n\
         property float y\nproperty float z\nproperty float nx\nproperty float ny\nproperty float nz\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n0123456789",
    )
    .unwrap();
    attempt("read_ply", 64 * MIB, || cdsmvs::io::ply::read_ply(&ply));
}

/// The normals of a depth map, the ONNX backend's halved input image and a COLMAP array read
/// back, each near the limit: the named error; and a PLY header's vertex count is not memory
/// asked for before the file shows it holds them.
#[test]
fn normals_halving_and_readers_near_the_limit_are_named_errors() {
    check_cases(&[
        ("child_normals", "normals", &["the normals of a 2048x2048 depth map needs about 48 MiB"]),
        (
            "child_downsample",
            "downsample_nearest2",
            &["halving an image to 1024x1024 (3 float channels) needs about 12 MiB"],
        ),
        (
            "child_read_colmap_array",
            "read_colmap_array",
            &["reading ", "d.geometric.bin (16777228 bytes) needs about 17 MiB"],
        ),
        ("child_read_ply_false_header", "read_ply", &["other", "claims.ply:13: file holds 10 bytes"]),
    ]);
}

/// The fallible copies give what the infallible ones gave: the same halved image, normals and
/// arrays, bit for bit.
#[test]
fn the_fallible_copies_hold_the_same_values() {
    let image = Array3::<f32>::from_shape_fn((3, 7, 9), |(c, y, x)| (c * 100 + y * 10 + x) as f32);
    let half = cdsmvs::io::images::downsample_nearest2(&image).unwrap();
    assert_eq!(half, cdsmvs::io::images::nearest_half(&image).to_owned());
    let tmp = tempfile::tempdir().unwrap();
    let depth = big_depth(33, 17);
    let p = tmp.path().join("a.pfm");
    cdsmvs::io::depth_maps::write_pfm(&p, depth.view()).unwrap();
    assert_eq!(cdsmvs::io::depth_maps::read_pfm(&p).unwrap(), depth);
    let rgb = cdsmvs::io::depth_maps::colourise_depth(depth.view(), None).unwrap();
    assert_eq!(rgb.dim(), (33, 17, 3));
    let c = tmp.path().join("c.png");
    cdsmvs::io::depth_maps::write_depth_colour_png(&c, depth.view(), None).unwrap();
    let back = image::open(&c).unwrap().to_rgb8();
    assert_eq!(back.as_raw().as_slice(), rgb.as_slice().unwrap());
    assert!(!Path::new(&tmp.path().join("missing.pfm")).exists());
    let e = cdsmvs::io::depth_maps::read_pfm(&tmp.path().join("missing.pfm")).unwrap_err();
    assert!(matches!(e, Error::Io { .. }), "{e}");
}
