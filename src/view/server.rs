//! The viewer's HTTP server: tiny_http over [`super::site`]. Only GET and HEAD of the site's paths
//! are answered; anything else gets an error status: another method 405, a path with `..`, a
//! backslash or a NUL 400, a request with a body 400, an unknown path 404, a range that is not one
//! satisfiable `bytes=` range 416, an HTTP version other than 1.0 and 1.1 505, headers over 16 KiB
//! 431. A malformed request line or header is answered by tiny_http
//! (400) before it reaches here. Each request is logged (`tracing`, info) with its status and
//! the bytes sent.

use std::net::SocketAddr;
use std::sync::Arc;

use tiny_http::{Header, Method, Request, Response, Server, StatusCode};

use super::site::{resolve, Page};
use super::Viewer;
use crate::error::{Error, Result};

/// A listening viewer server.
pub struct ViewerServer {
    server: Server,
    /// The address it listens on (the port chosen when 0 was asked for).
    pub addr: SocketAddr,
}

impl std::fmt::Debug for ViewerServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ViewerServer").field("addr", &self.addr).finish()
    }
}

/// What one request got (for the log and the tests).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Answer {
    pub status: u16,
    pub body: Vec<u8>,
    pub headers: Vec<(&'static str, String)>,
}

impl ViewerServer {
    /// Listens on `addr` (port 0: a free port).
    pub fn bind(addr: SocketAddr) -> Result<Self> {
        let server = Server::http(addr).map_err(|e| Error::InvalidOption {
            name: "--bind/--port",
            value: addr.to_string(),
            msg: format!(
                "cannot listen there: {e}; choose another --port (0: any free port) or --bind address"
            ),
        })?;
        let addr = server.server_addr().to_ip().ok_or_else(|| Error::InvalidOption {
            name: "--bind",
            value: addr.to_string(),
            msg: "not an IP address".into(),
        })?;
        Ok(Self { server, addr })
    }

    /// The page's URL.
    pub fn url(&self) -> String {
        match self.addr {
            SocketAddr::V6(a) => format!("http://[{}]:{}/", a.ip(), a.port()),
            SocketAddr::V4(a) => format!("http://{}:{}/", a.ip(), a.port()),
        }
    }

    /// Answers requests on `threads` threads until [`ViewerServer::unblock`] (or the process ends).
    pub fn serve(self: &Arc<Self>, viewer: Arc<Viewer>, threads: usize) {
        let workers: Vec<_> = (0..threads.max(1))
            .map(|_| {
                let (me, viewer) = (self.clone(), viewer.clone());
                std::thread::spawn(move || {
                    while let Ok(req) = me.server.recv() {
                        handle(&viewer, req);
                    }
                })
            })
            .collect();
        for w in workers {
            let _ = w.join();
        }
    }

    /// Stops [`ViewerServer::serve`].
    pub fn unblock(&self) {
        for _ in 0..64 {
            self.server.unblock();
        }
    }
}

fn handle(viewer: &Viewer, req: Request) {
    let range = req.headers().iter().find(|h| h.field.equiv("Range")).map(|h| h.value.as_str().to_string());
    let body_len = req.body_length().unwrap_or(0);
    let head = *req.method() == Method::Head;
    let v = req.http_version();
    let answer = if (v.0, v.1) != (1, 0) && (v.0, v.1) != (1, 1) {
        text(505, "only HTTP/1.0 and HTTP/1.1 are served")
    } else if req
        .headers()
        .iter()
        .map(|h| h.field.as_str().as_str().len() + h.value.as_str().len())
        .sum::<usize>()
        > MAX_HEADER_BYTES
    {
        text(431, "the request's headers are too large")
    } else {
        answer(viewer, req.method(), req.url(), range.as_deref(), body_len)
    };
    tracing::info!(
        method = %req.method(),
        url = %req.url(),
        status = answer.status,
        bytes = if head { 0 } else { answer.body.len() },
        "viewer request"
    );
    let mut resp = Response::from_data(if head { Vec::new() } else { answer.body.clone() })
        .with_status_code(StatusCode(answer.status))
        // Always a Content-Length, never chunks: the sizes are known.
        .with_chunked_threshold(usize::MAX);
    for (k, v) in &answer.headers {
        if let Ok(h) = Header::from_bytes(k.as_bytes(), v.as_bytes()) {
            resp.add_header(h);
        }
    }
    if head {
        if let Ok(h) = Header::from_bytes(&b"Content-Length"[..], answer.body.len().to_string().as_bytes()) {
            resp.add_header(h);
        }
    }
    // A client gone before the answer is its own business.
    let _ = req.respond(resp);
}

/// Largest total size of a request's headers answered (a browser sends a few hundred bytes).
const MAX_HEADER_BYTES: usize = 16 << 10;

fn text(status: u16, msg: &str) -> Answer {
    Answer {
        status,
        body: format!("{msg}\n").into_bytes(),
        headers: vec![("Content-Type", "text/plain; charset=utf-8".into())],
    }
}

/// The answer to a request (without the network: the server's whole logic).
pub fn answer(viewer: &Viewer, method: &Method, url: &str, range: Option<&str>, body_len: usize) -> Answer {
    if !matches!(method, Method::Get | Method::Head) {
        let mut a = text(405, "only GET and HEAD are served");
        a.headers.push(("Allow", "GET, HEAD".into()));
        return a;
    }
    if body_len > 0 {
        return text(400, "a GET request has no body");
    }
    let path = url.split(['?', '#']).next().unwrap_or("");
    let Some(path) = path.strip_prefix('/') else { return text(400, "the path must start with /") };
    if path.split('/').any(|p| p == ".." || p == ".") || path.contains(['\\', '\0']) || path.contains("%") {
        return text(400, "paths with .., ., backslashes or escapes are refused");
    }
    let page = match resolve(viewer, path) {
        Ok(Some(p)) => p,
        Ok(None) => return text(404, "no such page in the viewer"),
        Err(e) => {
            tracing::warn!("viewer: {path}: {e}");
            return text(500, &format!("{e}"));
        }
    };
    with_range(page, range)
}

fn with_range(page: Page, range: Option<&str>) -> Answer {
    let bytes = page.body.bytes();
    let len = bytes.len();
    let mut headers = vec![
        ("Content-Type", page.mime.to_string()),
        ("Accept-Ranges", "bytes".to_string()),
        ("X-Content-Type-Options", "nosniff".to_string()),
        ("Cache-Control", "no-cache".to_string()),
    ];
    let Some(r) = range else { return Answer { status: 200, body: bytes.to_vec(), headers } };
    match parse_range(r, len) {
        Some((a, b)) => {
            headers.push(("Content-Range", format!("bytes {a}-{b}/{len}")));
            Answer { status: 206, body: bytes[a..=b].to_vec(), headers }
        }
        None => {
            let mut ans = text(416, "the range is not one satisfiable bytes=FIRST-LAST range");
            ans.headers.push(("Content-Range", format!("bytes */{len}")));
            ans
        }
    }
}

/// One `bytes=` range of a body of `len` bytes as first and last byte, `None` when it is not one
/// satisfiable range (several ranges are not served).
pub fn parse_range(text: &str, len: usize) -> Option<(usize, usize)> {
    let spec = text.trim().strip_prefix("bytes=")?.trim();
    if spec.contains(',') || len == 0 {
        return None;
    }
    let (a, b) = spec.split_once('-')?;
    let num = |s: &str| -> Option<usize> {
        (!s.is_empty() && s.len() <= 19 && s.bytes().all(|c| c.is_ascii_digit())).then(|| s.parse().ok())?
    };
    match (a.trim(), b.trim()) {
        ("", suffix) => {
            let n = num(suffix)?;
            (n > 0).then(|| (len.saturating_sub(n), len - 1))
        }
        (first, "") => {
            let a = num(first)?;
            (a < len).then_some((a, len - 1))
        }
        (first, last) => {
            let (a, b) = (num(first)?, num(last)?);
            (a <= b && a < len).then(|| (a, b.min(len - 1)))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::parse_range;

    #[test]
    fn ranges() {
        assert_eq!(parse_range("bytes=0-9", 100), Some((0, 9)));
        assert_eq!(parse_range("bytes=90-", 100), Some((90, 99)));
        assert_eq!(parse_range("bytes=-10", 100), Some((90, 99)));
        assert_eq!(parse_range("bytes=50-1000000", 100), Some((50, 99)));
        for bad in [
            "bytes=100-",
            "bytes=9-0",
            "bytes=0-1,5-6",
            "bytes=-0",
            "bytes=99999999999999999999999-",
            "bytes=0-99999999999999999999999",
            "items=0-1",
            "bytes=a-b",
            "bytes=",
        ] {
            assert_eq!(parse_range(bad, 100), None, "{bad}");
        }
    }
}
