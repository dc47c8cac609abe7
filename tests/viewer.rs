//! `cdsmvs-run view` end to end: the real server on loopback, the export served by
//! `python3 -m http.server`, and the page in a real headless Chromium (software WebGL through
//! SwiftShader): it draws the cloud, has no uncaught script error and a view's panel shows its
//! depth image. Requests outside the viewer (path traversal, other methods, bad ranges, malformed
//! requests) get error statuses. The browser tests skip with a reason where no Chromium is installed.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::Duration;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"))
}

fn example() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("examples/synthetic")
}

/// The example's cloud and depth maps, made once for every test of this file.
struct Run {
    dir: PathBuf,
}

impl Run {
    fn ply(&self) -> PathBuf {
        self.dir.join("fused.ply")
    }
    fn depth(&self) -> PathBuf {
        self.dir.join("depth")
    }
}

fn run() -> &'static Run {
    static RUN: OnceLock<Run> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = tempfile::Builder::new().prefix("cdsmvs-viewer-").tempdir().unwrap().keep();
        // A killed earlier run's temporary file: removed with a warning, which the report lists.
        std::fs::write(dir.join(".fused.ply.tmp.999999999.0"), b"x").unwrap();
        let o = bin()
            .arg(example())
            .args([
                "--size",
                "320x256",
                "--refs",
                "0,1,2,3",
                "--views",
                "4",
                "--num-consistent",
                "1",
                "-q",
                "--out",
            ])
            .arg(dir.join("fused.ply"))
            .arg("--depth-dir")
            .arg(dir.join("depth"))
            .arg("--report")
            .arg(dir.join("run.html"))
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        Run { dir }
    })
}

/// A child process killed when dropped.
struct Served {
    child: Child,
    url: String,
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Reads lines of `child`'s stdout until one has `marker`; returns it.
fn line_with(child: &mut Child, marker: &str) -> String {
    let out = child.stdout.take().unwrap();
    let mut lines = BufReader::new(out).lines();
    for line in lines.by_ref() {
        let line = line.unwrap();
        if line.contains(marker) {
            // Keep reading in the background so the child never blocks on a full pipe.
            std::thread::spawn(move || lines.for_each(drop));
            return line;
        }
    }
    panic!("the process ended without printing {marker:?}");
}

/// `cdsmvs-run view` of the shared run's cloud with its scene and depth maps.
fn view_of_run() -> Command {
    let r = run();
    let mut cmd = bin();
    cmd.arg("view").arg(r.ply()).arg("--scene").arg(example()).arg("--depth-dir").arg(r.depth());
    cmd
}

fn serve(extra: &[&str]) -> Served {
    let mut child = view_of_run()
        .args(["--port", "0"])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let line = line_with(&mut child, "viewer: http://");
    let url = line.split_whitespace().nth(1).unwrap().to_string();
    Served { child, url }
}

fn host_port(url: &str) -> String {
    url.trim_start_matches("http://").trim_end_matches('/').to_string()
}

/// Sends `raw` to the server and returns the status code (0: no status line) and the body.
fn raw_request(url: &str, raw: &[u8]) -> (u16, Vec<u8>) {
    let mut s = TcpStream::connect(host_port(url)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let _ = s.write_all(raw);
    let mut buf = Vec::new();
    let _ = s.read_to_end(&mut buf);
    let text = String::from_utf8_lossy(&buf);
    let status = text.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    let body = match buf.windows(4).position(|w| w == b"\r\n\r\n") {
        Some(i) => buf[i + 4..].to_vec(),
        None => Vec::new(),
    };
    (status, body)
}

fn get(url: &str, path: &str, headers: &str) -> (u16, Vec<u8>) {
    raw_request(
        url,
        format!("GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n{headers}\r\n").as_bytes(),
    )
}

#[test]
fn server_answers_the_viewer_and_refuses_everything_else() {
    let s = serve(&[]);
    let (status, body) = get(&s.url, "/", "");
    assert_eq!(status, 200);
    assert!(String::from_utf8_lossy(&body).contains("viewer.js"));
    let (status, meta) = get(&s.url, "/data/meta.json", "");
    assert_eq!(status, 200);
    let meta: serde_json::Value = serde_json::from_slice(&meta).unwrap();
    let points = meta["points"].as_u64().unwrap();
    assert_eq!(points as usize, cdsmvs::io::ply::read_ply(run().ply()).unwrap().points.len());
    assert_eq!(meta["views"].as_array().unwrap().len(), 7, "every view of the scene");
    assert_eq!(meta["has_confidence"], true);
    let (status, level) = get(&s.url, "/data/level/0.bin", "");
    assert_eq!(status, 200);
    assert_eq!(level.len() as u64, meta["levels"][0].as_u64().unwrap() * 13);
    let (status, png) = get(&s.url, "/data/view/1/depth.png", "");
    assert_eq!(status, 200);
    assert!(png.starts_with(b"\x89PNG"));
    // A view without a depth map (view 5 was not estimated) has no depth picture.
    assert_eq!(get(&s.url, "/data/view/5/depth.png", "").0, 404);
    assert_eq!(get(&s.url, "/data/view/5/image.png", "").0, 200);

    // Ranges: one satisfiable range is served, anything else is 416.
    let (status, part) = get(&s.url, "/data/level/0.bin", "Range: bytes=0-9\r\n");
    assert_eq!((status, part.as_slice()), (206, &level[..10]));
    for bad in ["bytes=0-99999999999999999999999999", "bytes=99999999999-", "bytes=0-1,4-5", "bytes=x"] {
        assert_eq!(get(&s.url, "/data/level/0.bin", &format!("Range: {bad}\r\n")).0, 416, "{bad}");
    }
    // Nothing outside the viewer, however the path is spelt.
    let cargo =
        std::fs::read_to_string(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml")).unwrap();
    for path in [
        "/../Cargo.toml",
        "/data/../../Cargo.toml",
        "/%2e%2e/Cargo.toml",
        "/data/view/0/../../../../etc/passwd",
        "//etc/passwd",
        "/etc/passwd",
        "/data/view/99/depth.png",
        "/data/view/01/depth.png",
        "/data/view/0/other.png",
        "/data/level/9.bin",
        "/Cargo.toml",
        "/data/view/0/..%2f..%2fCargo.toml",
    ] {
        let (status, body) = get(&s.url, path, "");
        assert!((400..500).contains(&status), "{path}: status {status}");
        let body = String::from_utf8_lossy(&body);
        assert!(!body.contains("[package]") && !body.contains("root:"), "{path}: {body}");
        assert!(!cargo.is_empty());
    }
    let post =
        b"POST /data/meta.json HTTP/1.1\r\nHost: x\r\nContent-Length: 3\r\nConnection: close\r\n\r\nabc";
    assert_eq!(raw_request(&s.url, post).0, 405);
    // Malformed requests: an error status or a closed connection, never a crash.
    let long_header = format!("GET / HTTP/1.1\r\nX: {}\r\n\r\n", "a".repeat(200_000));
    for raw in [
        &b"HELLO\r\n\r\n"[..],
        b"GET\r\n\r\n",
        b"GET / HTTP/9.9\r\n\r\n",
        b"\x00\xff\xfe\r\n\r\n",
        long_header.as_bytes(),
    ] {
        let (status, _) = raw_request(&s.url, raw);
        assert!(
            status == 0 || status >= 400,
            "{:?}: status {status}",
            String::from_utf8_lossy(&raw[..raw.len().min(10)])
        );
    }
    // The server still answers.
    assert_eq!(get(&s.url, "/data/meta.json", "").0, 200);
}

#[test]
fn pyramid_is_cached_beside_the_cloud_and_export_refuses_inputs() {
    let r = run();
    let tmp = tempfile::tempdir().unwrap();
    let ply = tmp.path().join("cloud.ply");
    std::fs::copy(r.ply(), &ply).unwrap();
    let view = |extra: &[&str]| {
        bin().arg("view").arg(&ply).arg("--scene").arg(example()).args(extra).output().unwrap()
    };
    let export = tmp.path().join("site");
    let o = view(&["--export", export.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("built in"));
    assert!(tmp.path().join("cloud.ply.lod").is_file());
    assert!(export.join("index.html").is_file() && export.join("data/level/0.bin").is_file());
    let again = tmp.path().join("site2");
    let o = view(&["--export", again.to_str().unwrap()]);
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("read from"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(
        std::fs::read(export.join("data/level/0.bin")).unwrap(),
        std::fs::read(again.join("data/level/0.bin")).unwrap()
    );
    // A changed cloud is a new key: the pyramid is built again.
    let mut bytes = std::fs::read(&ply).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&ply, &bytes).unwrap();
    let o = view(&["--export", tmp.path().join("site3").to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("built in"));
    // The export may not write into what it shows.
    let o = view_of_run().arg("--export").arg(r.depth().join("site")).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("--export"), "{err}");
    // Depth maps without their scene have no cameras: a named error.
    let o = bin().arg("view").arg(r.ply()).arg("--depth-dir").arg(r.depth()).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("--scene"), "{err}");
    let o = bin().arg("view").arg(tmp.path().join("none.ply")).output().unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("no such PLY"));
}

// ---- in the browser ----

fn chromium() -> Option<PathBuf> {
    ["/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.is_file())
}

fn browser(chrome: &Path, args: &[&str], url: &str) -> std::process::Output {
    let profile = tempfile::tempdir().unwrap();
    Command::new(chrome)
        .args([
            "--headless",
            "--no-sandbox",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--window-size=1000,700",
            "--virtual-time-budget=20000",
        ])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .args(args)
        .arg(url)
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

/// The page at `base`: drawn, without script errors, view 1's panel with its depth image loaded,
/// and the screenshot shows the cloud where the canvas is.
fn check_page(chrome: &Path, base: &str) {
    let dom = browser(chrome, &["--dump-dom"], &format!("{base}index.html#view=1"));
    let dom = String::from_utf8_lossy(&dom.stdout);
    let status = dom.split("id=\"status\"").nth(1).and_then(|s| s.split('>').next()).unwrap_or("");
    assert!(status.contains("data-state=\"drawn\""), "not drawn: {status}\n{dom}");
    assert!(status.contains("data-errors=\"0\""), "script errors: {dom}");
    assert!(!status.contains("data-points=\"0\""), "no points: {status}");
    let depth_img = dom.split("<img").find(|s| s.contains("data-kind=\"depth\"")).unwrap_or("");
    assert!(depth_img.contains("data/view/1/depth.png"), "no depth image in the panel: {dom}");
    assert!(depth_img.contains("data-loaded=\"") && !depth_img.contains("data-loaded=\"0\""), "{depth_img}");
    assert!(dom.contains("id=\"panel-stats\" data-loaded=\"1\""), "the view's numbers: {dom}");

    let dir = tempfile::tempdir().unwrap();
    let shot = dir.path().join("shot.png");
    let o = browser(
        chrome,
        &[&format!("--screenshot={}", shot.display())],
        &format!("{base}index.html#frustums=0&size=6"),
    );
    assert!(shot.is_file(), "no screenshot: {}", String::from_utf8_lossy(&o.stderr));
    let img = image::open(&shot).unwrap().into_rgb8();
    // Right of the controls, the cloud: pixels unlike the background (32, 35, 40).
    let (w, h) = img.dimensions();
    let (mut differ, mut total) = (0usize, 0usize);
    for y in 0..h {
        for x in 260..w {
            let p = img.get_pixel(x, y).0;
            total += 1;
            let d = (p[0] as i32 - 32).abs() + (p[1] as i32 - 35).abs() + (p[2] as i32 - 40).abs();
            differ += usize::from(d > 40);
        }
    }
    let frac = differ as f64 / total as f64;
    assert!(frac > 0.02, "the cloud covers {:.2} % of the canvas", 100.0 * frac);
}

#[test]
fn browser_draws_the_served_viewer() {
    let Some(chrome) = chromium() else {
        eprintln!("skipped: no Chromium installed (apt-get install chromium; .ci/run installs it)");
        return;
    };
    let s = serve(&[]);
    check_page(&chrome, &s.url);
}

#[test]
fn browser_draws_the_export_from_a_static_server() {
    let Some(chrome) = chromium() else {
        eprintln!("skipped: no Chromium installed (apt-get install chromium; .ci/run installs it)");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let site = tmp.path().join("site");
    let o = view_of_run().arg("--export").arg(&site).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let child = Command::new("python3")
        .args(["-u", "-m", "http.server", "0", "--bind", "127.0.0.1", "--directory"])
        .arg(&site)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut served = Served { child, url: String::new() };
    let line = line_with(&mut served.child, "Serving HTTP");
    // "Serving HTTP on 127.0.0.1 port 40123 (http://127.0.0.1:40123/) ..."
    let port = line.split(" port ").nth(1).and_then(|s| s.split_whitespace().next()).unwrap();
    served.url = format!("http://127.0.0.1:{port}/");
    check_page(&chrome, &served.url);
}

// ---- the report ----

/// The page refers to nothing outside itself.
fn assert_self_contained(page: &str) {
    for external in ["src=\"http", "href=", "<script", "<link", "url("] {
        assert!(!page.contains(external), "the report refers outside itself: {external}");
    }
}

#[test]
fn one_shot_report_is_one_self_contained_page() {
    let page = std::fs::read_to_string(run().dir.join("run.html")).unwrap();
    assert_self_contained(&page);
    // Four views, each with a depth and a confidence thumbnail.
    assert_eq!(page.matches("<img alt=\"depth\" src=\"data:image/png;base64,").count(), 4);
    assert_eq!(page.matches("<img alt=\"confidence\" src=\"data:image/png;base64,").count(), 4);
    for part in [
        "Scene",
        "Models",
        "Options",
        "--num-consistent",
        "Time per part",
        "depth maps",
        "fusion",
        "Last-stage confidence",
        "Points by the other views that agreed",
        "Points kept per view",
    ] {
        assert!(page.contains(part), "{part} missing");
    }
    // The warning of the removed temporary file is listed.
    assert!(page.contains("999999999"), "the run's warning is missing");
    let points = cdsmvs::io::ply::read_ply(run().ply()).unwrap().points.len();
    assert!(page.contains(&format!("{points} points written")), "the cloud's size");
}

#[test]
fn fuse_report_and_report_path_checks() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("store");
    let o = bin()
        .arg("estimate")
        .arg(example())
        .args(["--size", "320x256", "--refs", "0,1,2", "--views", "3", "-q", "--work"])
        .arg(&store)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = tmp.path().join("fuse.html");
    let o = bin()
        .arg("fuse")
        .arg(example())
        .arg("--work")
        .arg(&store)
        .args(["--refs", "0,1,2", "--num-consistent", "1", "-q", "--out"])
        .arg(tmp.path().join("fused.ply"))
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let page = std::fs::read_to_string(&report).unwrap();
    assert_self_contained(&page);
    assert_eq!(page.matches("<img alt=\"depth\"").count(), 3);
    assert!(!page.contains("not counted by this fusion"), "the streaming fusion counts agreeing views");

    // --report is checked before any work: a folder, a missing folder, an input.
    let image = example().join("images/00000000.jpg");
    for (bad, why) in [
        (tmp.path().to_path_buf(), "is a folder"),
        (tmp.path().join("no/r.html"), "does not exist"),
        (image, "overwrite the input"),
    ] {
        let o = bin()
            .arg(example())
            .args(["--size", "320x256", "-q", "--out"])
            .arg(tmp.path().join("x.ply"))
            .arg("--report")
            .arg(&bad)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("--report") && err.contains(why),
            "{}: {err}",
            bad.display()
        );
        assert!(!tmp.path().join("x.ply").exists());
    }
}
