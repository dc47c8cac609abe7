//! One file from `http://`, `https://` or `file://`, into a given path, checked against its pinned
//! size and SHA-256, within an overall deadline and above a minimum rate.

use std::io::{Read, Write};
use std::path::Path;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use sha2::{Digest, Sha256};

use super::{FetchError, FetchOptions};
use crate::published::PinnedFile;

const CHUNK: usize = 1 << 16;

/// Where the rate and the deadline are checked from: bytes as they arrive.
struct Meter<'a> {
    url: &'a str,
    opts: &'a FetchOptions,
    start: Instant,
    window_start: Instant,
    window_bytes: u64,
}

impl<'a> Meter<'a> {
    fn new(url: &'a str, opts: &'a FetchOptions) -> Self {
        let now = Instant::now();
        Self { url, opts, start: now, window_start: now, window_bytes: 0 }
    }

    /// After `n` more bytes (0 on a silent tick): an error once the deadline has passed or a
    /// whole window brought less than the minimum rate.
    fn check(&mut self, n: u64) -> Result<(), FetchError> {
        let now = Instant::now();
        self.window_bytes += n;
        if now.duration_since(self.start) > self.opts.deadline {
            return Err(FetchError::Deadline {
                url: self.url.into(),
                seconds: self.opts.deadline.as_secs_f64(),
            });
        }
        let w = now.duration_since(self.window_start);
        if w >= self.opts.window {
            let rate = self.window_bytes as f64 / w.as_secs_f64();
            if rate < self.opts.min_rate as f64 {
                return Err(FetchError::TooSlow {
                    url: self.url.into(),
                    rate,
                    min_rate: self.opts.min_rate,
                    seconds: w.as_secs_f64(),
                });
            }
            self.window_start = now;
            self.window_bytes = 0;
        }
        Ok(())
    }

    fn remaining(&self) -> Duration {
        self.opts.deadline.saturating_sub(self.start.elapsed())
    }
}

/// Receives the bytes into `dest` and checks them against `pinned`.
struct Sink<'a> {
    url: &'a str,
    pinned: &'a PinnedFile,
    file: std::fs::File,
    dest: &'a Path,
    hash: Sha256,
    received: u64,
}

impl Sink<'_> {
    fn put(&mut self, b: &[u8]) -> Result<(), FetchError> {
        self.received += b.len() as u64;
        if self.received > self.pinned.size {
            return Err(FetchError::TooLong { url: self.url.into(), size: self.pinned.size });
        }
        self.hash.update(b);
        self.file.write_all(b).map_err(|e| FetchError::output(self.dest, e))
    }

    fn finish(self) -> Result<(), FetchError> {
        if self.received != self.pinned.size {
            return Err(FetchError::Truncated {
                url: self.url.into(),
                got: self.received,
                want: self.pinned.size,
            });
        }
        let sum: String = self.hash.finalize().iter().map(|x| format!("{x:02x}")).collect();
        if sum != self.pinned.sha256 {
            return Err(FetchError::Checksum {
                url: self.url.into(),
                got: sum,
                want: self.pinned.sha256.into(),
            });
        }
        self.file.sync_all().map_err(|e| FetchError::output(self.dest, e))
    }
}

// ring rather than rustls's default aws-lc-rs: no C build of aws-lc for the portable (zig) wheel.
// Its provider is "deprecated" only for lacking post-quantum key exchange, which public weights
// fetched over HTTPS do not need.
#[allow(deprecated)]
fn agent(opts: &FetchOptions) -> ureq::Agent {
    let tls = ureq::tls::TlsConfig::builder()
        .provider(ureq::tls::TlsProvider::Rustls)
        .unversioned_rustls_crypto_provider(Arc::new(rustls::crypto::ring::default_provider()))
        .build();
    ureq::Agent::config_builder()
        .tls_config(tls)
        .http_status_as_error(false)
        // A backstop: the meter gives up at the deadline itself, with the clearer error.
        .timeout_global(Some(opts.deadline + Duration::from_secs(1)))
        .timeout_connect(Some(opts.window.min(opts.deadline)))
        .timeout_recv_response(Some(opts.window.min(opts.deadline)))
        .build()
        .new_agent()
}

fn http_error(url: &str, e: ureq::Error, opts: &FetchOptions) -> FetchError {
    match e {
        ureq::Error::Timeout(what) => FetchError::NoAnswer {
            url: url.into(),
            what: what.to_string(),
            seconds: opts.window.min(opts.deadline).as_secs_f64(),
        },
        other => FetchError::Connect { url: url.into(), msg: other.to_string() },
    }
}

fn fetch_http(
    url: &str,
    sink: &mut Sink<'_>,
    opts: &FetchOptions,
    progress: &mut dyn FnMut(u64, u64),
) -> Result<(), FetchError> {
    let resp = agent(opts).get(url).call().map_err(|e| http_error(url, e, opts))?;
    let status = resp.status().as_u16();
    if status != 200 {
        return Err(FetchError::Http { url: url.into(), status });
    }
    let mut reader = resp.into_body().into_reader();
    // The reads run on their own thread so that a silent connection is noticed within a window,
    // not only at the deadline; the thread ends with the connection (at the latest at the deadline).
    let (tx, rx) = mpsc::sync_channel::<std::io::Result<Vec<u8>>>(8);
    std::thread::Builder::new()
        .name("cdsmvs-fetch".into())
        .spawn(move || loop {
            let mut buf = vec![0u8; CHUNK];
            let r = reader.read(&mut buf).map(|n| {
                buf.truncate(n);
                buf
            });
            let end = matches!(&r, Ok(b) if b.is_empty()) || r.is_err();
            if tx.send(r).is_err() || end {
                return;
            }
        })
        .map_err(|e| FetchError::Connect {
            url: url.into(),
            msg: format!("could not start a thread: {e}"),
        })?;
    let mut meter = Meter::new(url, opts);
    let tick = (opts.window / 4).max(Duration::from_millis(20));
    loop {
        match rx.recv_timeout(tick.min(meter.remaining().max(Duration::from_millis(1)))) {
            Ok(Ok(b)) if b.is_empty() => return Ok(()),
            Ok(Ok(b)) => {
                sink.put(&b)?;
                progress(sink.received, sink.pinned.size);
                meter.check(b.len() as u64)?;
            }
            Ok(Err(e)) => {
                // The body ended early: a timeout is ureq's overall deadline, anything else a
                // connection that closed (or broke) before the pinned size.
                let late = meter.start.elapsed() >= opts.deadline;
                return Err(match e.kind() {
                    _ if late => {
                        FetchError::Deadline { url: url.into(), seconds: opts.deadline.as_secs_f64() }
                    }
                    std::io::ErrorKind::TimedOut => {
                        FetchError::Deadline { url: url.into(), seconds: opts.deadline.as_secs_f64() }
                    }
                    _ => {
                        FetchError::Truncated { url: url.into(), got: sink.received, want: sink.pinned.size }
                    }
                });
            }
            Err(mpsc::RecvTimeoutError::Timeout) => meter.check(0)?,
            Err(mpsc::RecvTimeoutError::Disconnected) => return Ok(()),
        }
    }
}

fn fetch_file(
    url: &str,
    path: &str,
    sink: &mut Sink<'_>,
    opts: &FetchOptions,
    progress: &mut dyn FnMut(u64, u64),
) -> Result<(), FetchError> {
    let mut f =
        std::fs::File::open(path).map_err(|e| FetchError::Connect { url: url.into(), msg: e.to_string() })?;
    let mut meter = Meter::new(url, opts);
    let mut buf = vec![0u8; CHUNK];
    loop {
        let n = f.read(&mut buf).map_err(|e| FetchError::Connect { url: url.into(), msg: e.to_string() })?;
        if n == 0 {
            return Ok(());
        }
        sink.put(&buf[..n])?;
        progress(sink.received, sink.pinned.size);
        meter.check(n as u64)?;
    }
}

/// Fetches `url` into `dest` (created; a partial file is the caller's to remove) and checks it.
pub fn download(
    url: &str,
    pinned: &PinnedFile,
    dest: &Path,
    opts: &FetchOptions,
    progress: &mut dyn FnMut(u64, u64),
) -> Result<(), FetchError> {
    let file = std::fs::File::create(dest).map_err(|e| FetchError::output(dest, e))?;
    let mut sink = Sink { url, pinned, file, dest, hash: Sha256::new(), received: 0 };
    if let Some(path) = url.strip_prefix("file://") {
        fetch_file(url, path, &mut sink, opts, progress)?;
    } else {
        fetch_http(url, &mut sink, opts, progress)?;
    }
    sink.finish()
}
