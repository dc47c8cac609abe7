//! `cdsmvs-run models get` against a real loopback HTTP server serving ../shared/weights/official
//! in the authors' layout (`pretrained/NAME/FILE`), well and badly: each name, a 404, a truncated
//! file, wrong bytes, a server that accepts and never answers, one that trickles, a download
//! killed midway, a data folder that cannot be written, an existing good set.

use std::io::{BufRead, BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use cdsmvs::io::models::ModelSet;

const BIN: &str = env!("CARGO_BIN_EXE_cdsmvs-run");

fn shared() -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/weights/official");
    if p.is_dir() {
        return Some(p);
    }
    assert!(std::env::var("CI").as_deref() != Ok("true"), "{} is missing under CI=true", p.display());
    eprintln!("skipped: {} is absent", p.display());
    None
}

/// How the server answers: by the first path segment of the request.
fn respond(mut s: TcpStream, root: &Path) {
    let mut r = BufReader::new(s.try_clone().unwrap());
    let mut line = String::new();
    if r.read_line(&mut line).is_err() {
        return;
    }
    loop {
        let mut h = String::new();
        if r.read_line(&mut h).unwrap_or(0) <= 2 {
            break;
        }
    }
    let path = line.split_whitespace().nth(1).unwrap_or("/").to_string();
    let (mode, rest) = path.trim_start_matches('/').split_once('/').unwrap_or(("", ""));
    if mode == "silent" {
        std::thread::sleep(Duration::from_secs(30));
        return;
    }
    let file = root.join(rest);
    let Ok(mut body) = std::fs::read(&file) else {
        let _ = s.write_all(b"HTTP/1.1 404 Not Found\r\ncontent-length: 0\r\nconnection: close\r\n\r\n");
        return;
    };
    let len = body.len();
    if mode == "wrong" {
        body[len / 2] ^= 0x55;
    }
    let head = format!("HTTP/1.1 200 OK\r\ncontent-length: {len}\r\nconnection: close\r\n\r\n");
    let _ = s.write_all(head.as_bytes());
    match mode {
        "truncate" => {
            let _ = s.write_all(&body[..len / 2]);
        }
        "trickle" => {
            for b in &body {
                if s.write_all(&[*b]).is_err() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(200));
            }
        }
        _ => {
            let _ = s.write_all(&body);
        }
    }
}

/// A loopback server over a temporary `pretrained/NAME/FILE` tree of links to `official`.
struct Server {
    port: u16,
    _tree: tempfile::TempDir,
}

impl Server {
    fn start(official: &Path) -> Self {
        let tree = tempfile::tempdir().unwrap();
        for e in std::fs::read_dir(official).unwrap() {
            let e = e.unwrap();
            let dir = tree.path().join("pretrained").join(e.file_name());
            std::fs::create_dir_all(&dir).unwrap();
            for f in std::fs::read_dir(e.path()).unwrap() {
                let f = f.unwrap();
                std::os::unix::fs::symlink(f.path(), dir.join(f.file_name())).unwrap();
            }
        }
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        let root = tree.path().to_path_buf();
        std::thread::spawn(move || {
            for s in listener.incoming().flatten() {
                let root = root.clone();
                std::thread::spawn(move || respond(s, &root));
            }
        });
        Self { port, _tree: tree }
    }

    fn url(&self, mode: &str) -> String {
        format!("http://127.0.0.1:{}/{mode}", self.port)
    }
}

/// `models get` with a 1 s rate window and, unless `extra` sets them, 1000 bytes/s and 20 s.
fn get(name: &str, base: &str, dir: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["--rate-window", "1", "-q"];
    for (opt, default) in [("--min-rate", "1000"), ("--deadline", "20")] {
        if !extra.contains(&opt) {
            args.extend([opt, default]);
        }
    }
    Command::new(BIN)
        .args(["models", "get", name, "--base-url", base, "--dir"])
        .arg(dir)
        .args(args)
        .args(extra)
        .output()
        .unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The folder holds nothing but the finished sets named (no staging folder, no partial file).
fn only(dir: &Path, names: &[&str]) {
    let mut have: Vec<String> = match std::fs::read_dir(dir) {
        Ok(rd) => rd.map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect(),
        Err(_) => Vec::new(),
    };
    have.sort();
    assert_eq!(have, names, "{}", dir.display());
}

fn mode(p: &Path) -> u32 {
    use std::os::unix::fs::PermissionsExt;
    std::fs::metadata(p).unwrap().permissions().mode() & 0o777
}

#[test]
fn each_name_is_fetched_checked_and_readable_by_others() {
    let Some(official) = shared() else { return };
    let server = Server::start(&official);
    let dir = tempfile::tempdir().unwrap();
    for name in ["both_dtu_blended", "dtu_only", "fine_tuning_on_blended"] {
        let t = Instant::now();
        let o = get(name, &server.url("ok"), dir.path(), &[]);
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        let set_dir = dir.path().join(name);
        assert_eq!(String::from_utf8_lossy(&o.stdout).trim(), set_dir.display().to_string());
        eprintln!("{name}: fetched and converted in {:.2} s", t.elapsed().as_secs_f64());
        let set = ModelSet::open(&set_dir).unwrap();
        let src = set.source().unwrap();
        assert_eq!(src.name, name);
        assert!(src.terms.contains("never redistributed"), "{}", src.terms);
        assert_eq!(mode(&set_dir), 0o755);
        for e in std::fs::read_dir(&set_dir).unwrap() {
            assert_eq!(mode(&e.unwrap().path()), 0o644);
        }
    }
    only(dir.path(), &["both_dtu_blended", "dtu_only", "fine_tuning_on_blended"]);
    let o = Command::new(BIN).args(["models", "list", "--dir"]).arg(dir.path()).output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && out.contains("DTU only") && out.contains("(default)"), "{out}");
}

#[test]
fn a_404_a_truncated_file_and_wrong_bytes_are_named_and_leave_nothing() {
    let Some(official) = shared() else { return };
    let server = Server::start(&official);
    let dir = tempfile::tempdir().unwrap();
    for (base, want) in [
        (server.url("ok/missing"), "HTTP 404"),
        (server.url("truncate"), "bytes arrived"),
        (server.url("wrong"), "is not the pinned"),
    ] {
        let o = get("dtu_only", &base, dir.path(), &[]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains(want), "{base}: {}", stderr(&o));
        only(dir.path(), &[]);
    }
    let o = get("no_such_set", &server.url("ok"), dir.path(), &[]);
    assert!(stderr(&o).contains("choose one of: both_dtu_blended"), "{}", stderr(&o));
    let o = get("dtu_only", "ftp://example.org", dir.path(), &[]);
    assert!(stderr(&o).contains("neither http(s):// nor file://"), "{}", stderr(&o));
}

#[test]
fn a_silent_server_and_a_trickling_one_are_given_up_within_the_window() {
    let Some(official) = shared() else { return };
    let server = Server::start(&official);
    let dir = tempfile::tempdir().unwrap();
    for (mode, want) in [("silent", "did not answer"), ("trickle", "too slow")] {
        let t = Instant::now();
        let o = get("dtu_only", &server.url(mode), dir.path(), &[]);
        let s = t.elapsed().as_secs_f64();
        assert!(!o.status.success());
        assert!(stderr(&o).contains(want), "{mode}: {}", stderr(&o));
        assert!(s < 10.0, "{mode}: gave up only after {s:.1} s");
        only(dir.path(), &[]);
    }
    // The deadline bounds a download that keeps the minimum rate.
    let o = get("dtu_only", &server.url("trickle"), dir.path(), &["--min-rate", "1", "--deadline", "2"]);
    assert!(stderr(&o).contains("deadline of 2 s"), "{}", stderr(&o));
    only(dir.path(), &[]);
}

#[test]
fn a_killed_download_leaves_a_staging_folder_the_next_fetch_removes() {
    let Some(official) = shared() else { return };
    let server = Server::start(&official);
    let dir = tempfile::tempdir().unwrap();
    let mut child = Command::new(BIN)
        .args(["models", "get", "dtu_only", "--base-url", &server.url("trickle"), "--dir"])
        .arg(dir.path())
        .args(["--min-rate", "1", "-q"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t = Instant::now();
    let staging = loop {
        let found = std::fs::read_dir(dir.path())
            .unwrap()
            .flatten()
            .find(|e| e.file_name().to_string_lossy().starts_with(".dtu_only"));
        if let Some(e) = found {
            break e.path();
        }
        assert!(t.elapsed() < Duration::from_secs(10), "no staging folder appeared");
        std::thread::sleep(Duration::from_millis(50));
    };
    std::thread::sleep(Duration::from_millis(500));
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(staging.is_dir(), "SIGKILL leaves the staging folder");
    assert!(!dir.path().join("dtu_only").exists());
    let o = get("dtu_only", &server.url("ok"), dir.path(), &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    only(dir.path(), &["dtu_only"]);
}

#[test]
fn an_unwritable_folder_and_a_file_in_the_way_are_named() {
    let Some(official) = shared() else { return };
    let server = Server::start(&official);
    let t = tempfile::tempdir().unwrap();
    // A folder that cannot be created (root ignores permission bits: /proc refuses everyone).
    let o = get("dtu_only", &server.url("ok"), Path::new("/proc/cdsmvs-models"), &[]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("/proc/cdsmvs-models") && stderr(&o).contains("--dir"), "{}", stderr(&o));
    // A folder that exists but takes no new folder: said so, not "no such file".
    let o = get("dtu_only", &server.url("ok"), Path::new("/proc/self"), &[]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("/proc/self: a folder cannot be created in it"), "{}", stderr(&o));
    let file = t.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let o = get("dtu_only", &server.url("ok"), &file, &[]);
    assert!(stderr(&o).contains("is a file"), "{}", stderr(&o));
    std::fs::create_dir(t.path().join("d")).unwrap();
    std::os::unix::fs::symlink(&file, t.path().join("d/dtu_only")).unwrap();
    let o = get("dtu_only", &server.url("ok"), &t.path().join("d"), &[]);
    assert!(stderr(&o).contains("symbolic link"), "{}", stderr(&o));
    assert_eq!(std::fs::read(&file).unwrap(), b"x");
}

#[test]
fn a_good_set_is_kept_and_a_damaged_one_survives_a_failed_fetch() {
    let Some(official) = shared() else { return };
    let server = Server::start(&official);
    let dir = tempfile::tempdir().unwrap();
    assert!(get("dtu_only", &server.url("ok"), dir.path(), &[]).status.success());
    let set = dir.path().join("dtu_only");
    let before = std::fs::read(set.join("manifest.json")).unwrap();
    // Already there: nothing is downloaded (the server would answer 404).
    let o = get("dtu_only", &server.url("ok/missing"), dir.path(), &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(std::fs::read(set.join("manifest.json")).unwrap(), before);
    // A damaged set is fetched again; when that fails, it is left as it was.
    std::fs::write(set.join("stage1_vis.onnx"), b"damaged").unwrap();
    let o = get("dtu_only", &server.url("truncate"), dir.path(), &[]);
    assert!(!o.status.success());
    assert_eq!(std::fs::read(set.join("stage1_vis.onnx")).unwrap(), b"damaged");
    only(dir.path(), &["dtu_only"]);
    let o = get("dtu_only", &server.url("ok"), dir.path(), &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    ModelSet::open(&set).unwrap();
    only(dir.path(), &["dtu_only"]);
}

fn run_scene(scene: &Path, data: &Path, extra: &[&str]) -> Output {
    let out = data.join("fused.ply");
    Command::new(BIN)
        .arg(scene)
        .args(["--size", "320x256", "--refs", "0,1", "--views", "3", "--num-consistent", "1", "--out"])
        .arg(&out)
        .args(extra)
        .env("XDG_DATA_HOME", data)
        .output()
        .unwrap()
}

#[test]
fn models_name_runs_a_fetched_set_and_the_notice_shows_only_for_our_weights_on_photographs() {
    let Some(official) = shared() else { return };
    let server = Server::start(&official);
    let data = tempfile::tempdir().unwrap();
    let root = data.path().join("cdsmvs/models");
    let o = Command::new(BIN)
        .args(["models", "get", "both_dtu_blended", "--base-url", &server.url("ok"), "-q"])
        .env("XDG_DATA_HOME", data.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        String::from_utf8_lossy(&o.stdout).trim(),
        root.join("both_dtu_blended").display().to_string()
    );
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let example = repo.join("examples/synthetic");
    let dtu = official.join("../../data/dtu_scan24");
    let notice = "cdsmvs-run models get both_dtu_blended";
    // The fetched set by name: no notice, on photographs either.
    let o = run_scene(&dtu, data.path(), &["--models", "both_dtu_blended"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!stderr(&o).contains(notice), "{}", stderr(&o));
    // Our weights on photographs: once; -q hides it; on our synthetic example: never.
    let o = run_scene(&dtu, data.path(), &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(stderr(&o).matches(notice).count(), 1, "{}", stderr(&o));
    assert!(stderr(&o).contains("115,793") && stderr(&o).contains("1,551,822"), "{}", stderr(&o));
    let o = run_scene(&dtu, data.path(), &["-q"]);
    assert!(o.status.success() && !stderr(&o).contains(notice), "{}", stderr(&o));
    let o = run_scene(&example, data.path(), &[]);
    assert!(o.status.success() && !stderr(&o).contains(notice), "{}", stderr(&o));
    // A published name not fetched: the error says how to fetch it.
    let o = run_scene(&example, data.path(), &["--models", "dtu_only"]);
    assert!(!o.status.success() && stderr(&o).contains("cdsmvs-run models get dtu_only"), "{}", stderr(&o));
}

#[test]
fn a_set_moved_aside_by_a_fetch_killed_between_its_renames_is_put_back() {
    let Some(official) = shared() else { return };
    let server = Server::start(&official);
    let dir = tempfile::tempdir().unwrap();
    assert!(get("dtu_only", &server.url("ok"), dir.path(), &[]).status.success());
    // As `swap_in` leaves it when killed after moving the old set aside (pid 2^22: never running).
    let aside = dir.path().join(".dtu_only.tmp.4194304.0");
    std::fs::rename(dir.path().join("dtu_only"), &aside).unwrap();
    let o = get("dtu_only", &server.url("ok/missing"), dir.path(), &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    only(dir.path(), &["dtu_only"]);
}
