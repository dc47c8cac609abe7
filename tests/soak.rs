//! The soak test: two `estimate --shard K/2` processes over one depth store of a few hundred small
//! views, each SIGKILLed at seeded random moments many times and restarted until it finishes, then
//! `fuse`. The store and the cloud must equal those of one uninterrupted run, byte for byte, and no
//! temporary file may be left.
//!
//! The scene is the bundled example's 7 views repeated in groups, each group's world shifted (so
//! the groups' clouds lie side by side), at 64x64 on the native backend with one thread per
//! process. `SOAK_GROUPS` (default 30: 210 views), `SOAK_KILLS` (default 60 kills in all) and
//! `SOAK_SEED` change it; the test prints its numbers.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const ESTIMATE: [&str; 8] = ["--size", "64x64", "--views", "3", "--threads", "1", "--backend", "native"];
const FUSE: [&str; 5] = ["--disp-thresh", "0.5", "--threads", "1", "-q"];

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cdsmvs-run"))
}

fn example() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("examples/synthetic")
}

fn env_or(name: &str, default: u64) -> u64 {
    std::env::var(name).ok().and_then(|s| s.trim().parse().ok()).unwrap_or(default)
}

/// xorshift64*, seeded.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
}

/// Parses a cam file of the example into its 4x4 extrinsic rows and the rest of the text.
fn read_cam(path: &Path) -> ([[f64; 4]; 4], String) {
    let text = std::fs::read_to_string(path).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0].trim(), "extrinsic", "{}", path.display());
    let mut e = [[0.0; 4]; 4];
    for (r, row) in e.iter_mut().enumerate() {
        let v: Vec<f64> = lines[1 + r].split_whitespace().map(|t| t.parse().unwrap()).collect();
        row.copy_from_slice(&v);
    }
    (e, lines[5..].join("\n") + "\n")
}

/// `groups` copies of the example's views (ids `g * 7 + i`), group `g`'s world shifted by
/// `(12 g, 0, 0)`: `t' = t - R d`. Each view's sources are its group's, as the example ranks them.
fn make_scene(dir: &Path, groups: usize) -> usize {
    let src = example();
    std::fs::create_dir_all(dir.join("images")).unwrap();
    std::fs::create_dir_all(dir.join("cams")).unwrap();
    let pair = std::fs::read_to_string(src.join("pair.txt")).unwrap();
    let pair: Vec<&str> = pair.lines().filter(|l| !l.trim().is_empty()).collect();
    let n0: usize = pair[0].trim().parse().unwrap();
    let mut out_pair = format!("{}\n", n0 * groups);
    for g in 0..groups {
        let d = [12.0 * g as f64, 0.0, 0.0];
        for i in 0..n0 {
            let id = g * n0 + i;
            std::fs::copy(src.join(format!("images/{i:08}.jpg")), dir.join(format!("images/{id:08}.jpg")))
                .unwrap();
            let (mut e, rest) = read_cam(&src.join(format!("cams/{i:08}_cam.txt")));
            for (r, row) in e.iter_mut().enumerate().take(3) {
                row[3] -= (0..3).map(|c| row[c] * d[c]).sum::<f64>();
                let _ = r;
            }
            let mut text = String::from("extrinsic\n");
            for row in e {
                text += &format!("{} {} {} {}\n", row[0], row[1], row[2], row[3]);
            }
            text += &rest;
            std::fs::write(dir.join(format!("cams/{id:08}_cam.txt")), text).unwrap();
            // Sources line: "K j score j score ..", ids shifted into the group.
            let line: Vec<&str> = pair[2 + 2 * i].split_whitespace().collect();
            let mut s = line[0].to_string();
            for p in line[1..].chunks(2) {
                let j: usize = p[0].parse().unwrap();
                s += &format!(" {} {}", g * n0 + j, p[1]);
            }
            out_pair += &format!("{id}\n{s}\n");
        }
    }
    std::fs::write(dir.join("pair.txt"), out_pair).unwrap();
    n0 * groups
}

fn estimate(scene: &Path, work: &Path, shard: Option<&str>) -> Command {
    let mut c = bin();
    c.arg("estimate").arg(scene).arg("--work").arg(work).args(ESTIMATE).arg("-q");
    if let Some(s) = shard {
        c.args(["--shard", s]);
    }
    c.stdout(Stdio::null()).stderr(Stdio::piped());
    c
}

fn fuse(scene: &Path, work: &Path, out: &Path) {
    let o = bin()
        .arg("fuse")
        .arg(scene)
        .arg("--work")
        .arg(work)
        .arg("--out")
        .arg(out)
        .args(FUSE)
        .output()
        .unwrap();
    assert!(o.status.success(), "fuse: {}", String::from_utf8_lossy(&o.stderr));
}

/// Every file of a store except the lock files, by relative path.
fn store_files(root: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    for sub in ["", "depth", "records"] {
        for e in std::fs::read_dir(root.join(sub)).unwrap() {
            let e = e.unwrap();
            if e.file_type().unwrap().is_file() {
                let rel = Path::new(sub).join(e.file_name()).to_string_lossy().into_owned();
                out.insert(rel, std::fs::read(e.path()).unwrap());
            }
        }
    }
    out
}

/// Temporary files (the crate's `.NAME.tmp.PID.N`) anywhere under `dir`.
fn temp_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if cdsmvs::io::atomic::temp_owner(&e.file_name().to_string_lossy()).is_some() {
                out.push(p);
            }
        }
    }
    out
}

struct Shard {
    name: &'static str,
    child: Option<Child>,
    kill_at: Instant,
    done: bool,
    starts: usize,
    kills: usize,
}

#[test]
fn two_shards_killed_at_random_many_times_give_the_uninterrupted_store_and_cloud() {
    let groups = env_or("SOAK_GROUPS", 30) as usize;
    let max_kills = env_or("SOAK_KILLS", 60) as usize;
    let seed = env_or("SOAK_SEED", 20261220) | 1;
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("scene");
    let views = make_scene(&scene, groups);

    // The uninterrupted run: one process, then fuse.
    let t0 = Instant::now();
    let o = estimate(&scene, &tmp.path().join("ref"), None).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let reference_secs = t0.elapsed().as_secs_f64();
    let ref_ply = tmp.path().join("ref.ply");
    fuse(&scene, &tmp.path().join("ref"), &ref_ply);

    // A start that finds every view done: the cost of a restart (models, hashing, records).
    let t = Instant::now();
    let o = estimate(&scene, &tmp.path().join("ref"), None).output().unwrap();
    assert!(o.status.success());
    let startup_ms = (t.elapsed().as_secs_f64() * 1000.0) as u64;
    let per_view_ms = ((reference_secs * 1000.0) as u64).saturating_sub(startup_ms) / views as u64;
    // Kills from half-way through a start to about `span` views into the run, so that the kills
    // asked for are spread over the whole store (each start gets about span / 2 views done).
    let span = (2 * views / max_kills.max(1)).max(1) as u64;
    let window_ms = (startup_ms / 2 + span * per_view_ms).max(20);
    let mut rng = Rng(seed);
    let work = tmp.path().join("work");
    let mut shards: Vec<Shard> = ["0/2", "1/2"]
        .into_iter()
        .map(|name| Shard { name, child: None, kill_at: Instant::now(), done: false, starts: 0, kills: 0 })
        .collect();
    let t1 = Instant::now();
    let deadline = t1 + Duration::from_secs(600);
    while shards.iter().any(|s| !s.done) {
        assert!(Instant::now() < deadline, "the soak did not finish in 10 minutes");
        let kills_so_far: usize = shards.iter().map(|s| s.kills).sum();
        for s in shards.iter_mut().filter(|s| !s.done) {
            match &mut s.child {
                None => {
                    s.child = Some(estimate(&scene, &work, Some(s.name)).spawn().unwrap());
                    s.starts += 1;
                    s.kill_at = Instant::now() + Duration::from_millis(startup_ms / 2 + rng.below(window_ms));
                }
                Some(child) => {
                    if let Some(status) = child.try_wait().unwrap() {
                        let mut err = String::new();
                        if let Some(mut e) = child.stderr.take() {
                            std::io::Read::read_to_string(&mut e, &mut err).unwrap();
                        }
                        assert!(status.success(), "shard {} failed ({status}): {err}", s.name);
                        s.done = true;
                        s.child = None;
                    } else if kills_so_far < max_kills && Instant::now() >= s.kill_at {
                        child.kill().unwrap();
                        child.wait().unwrap();
                        s.kills += 1;
                        s.child = None;
                    }
                }
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let soak_secs = t1.elapsed().as_secs_f64();
    let kills: usize = shards.iter().map(|s| s.kills).sum();
    let starts: usize = shards.iter().map(|s| s.starts).sum();
    // The last start of each shard finished the store; a fresh run now skips every view.
    let o = bin().arg("estimate").arg(&scene).arg("--work").arg(&work).args(ESTIMATE).output().unwrap();
    let summary = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success() && summary.contains(&format!("{views} views: {views} skipped")), "{summary}");
    let out = tmp.path().join("soak.ply");
    fuse(&scene, &work, &out);
    eprintln!(
        "soak: {views} views, 2 shard processes, {kills} kills over {starts} starts (seed {seed}); \
         uninterrupted estimate {reference_secs:.1} s (a start: {startup_ms} ms, a view: {per_view_ms} ms), \
         soak {soak_secs:.1} s"
    );
    assert!(kills >= max_kills.min(10), "only {kills} kills happened (views finish too fast?)");
    assert_eq!(temp_files(&work), Vec::<PathBuf>::new(), "temporary files left");
    let (got, want) = (store_files(&work), store_files(&tmp.path().join("ref")));
    assert_eq!(got.keys().collect::<Vec<_>>(), want.keys().collect::<Vec<_>>());
    for (name, bytes) in &want {
        assert!(&got[name] == bytes, "{name} differs from the uninterrupted run's");
    }
    assert!(std::fs::read(&out).unwrap() == std::fs::read(&ref_ply).unwrap(), "the clouds differ");
}
