"""`make published-models` / `python -m cdsmvs.published` against a loopback HTTP server that
serves ../shared/weights/official as the authors' `pretrained/` folder."""

from __future__ import annotations

import hashlib
import http.server
import json
import os
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import REPO, require_shared

from cdsmvs import published as pub


class _Mirror(http.server.ThreadingHTTPServer):
    """Serves ``root/NAME/FILE`` at ``/pretrained/NAME/FILE``; ``mode`` breaks it on purpose."""

    daemon_threads = True

    def __init__(self, root: Path) -> None:
        super().__init__(("127.0.0.1", 0), _Handler)
        self.root = root
        self.mode = "ok"
        self.requests: list[str] = []


class _Handler(http.server.BaseHTTPRequestHandler):
    server: _Mirror

    def log_message(self, format: str, *args: object) -> None:  # quiet
        pass

    def do_GET(self) -> None:
        self.server.requests.append(self.path)
        parts = self.path.strip("/").split("/")
        path = self.server.root.joinpath(*parts[1:]) if parts[:1] == ["pretrained"] else None
        if path is None or not path.is_file() or self.server.mode == "404":
            self.send_error(404, "Not Found")
            return
        data = path.read_bytes()
        mode = self.server.mode
        if mode == "silent":
            time.sleep(5)
            return
        if mode == "corrupt":
            data = data[:100] + bytes([data[100] ^ 0xFF]) + data[101:]
        self.send_response(200)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        if mode == "trickle":
            for b in data[:50]:
                self.wfile.write(bytes([b]))
                self.wfile.flush()
                time.sleep(0.2)
            return
        if mode == "truncated":
            self.wfile.write(data[: len(data) // 2])
            self.close_connection = True
            return
        self.wfile.write(data)


@pytest.fixture(scope="module")
def mirror() -> Iterator[_Mirror]:
    root = require_shared("weights", "official")
    server = _Mirror(root)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.1}, daemon=True)
    thread.start()
    try:
        yield server
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=10)


def _url(server: _Mirror) -> str:
    host, port = server.server_address[:2]
    return f"http://{host}:{port}"


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*")) if folder.exists() else []


def test_pins_match_the_shared_copy() -> None:
    root = require_shared("weights", "official")
    for name, p in pub.PUBLISHED.items():
        for f in p.files:
            path = root / name / f.name
            assert path.stat().st_size == f.size, path
            assert hashlib.sha256(path.read_bytes()).hexdigest() == f.sha256, path


@pytest.mark.parametrize("name", sorted(pub.PUBLISHED))
def test_every_checkpoint_downloads_and_checks(mirror: _Mirror, tmp_path: Path, name: str) -> None:
    mirror.mode = "ok"
    folder = pub.get_published(name, _url(mirror), tmp_path, download_only=True)
    assert sorted(p.name for p in folder.iterdir()) == sorted(f.name for f in pub.PUBLISHED[name].files)
    # A second run reuses the checked files: no request.
    before = len(mirror.requests)
    pub.get_published(name, _url(mirror), tmp_path, download_only=True)
    assert len(mirror.requests) == before


@pytest.mark.parametrize(
    ("mode", "error"),
    [
        ("404", pub.DownloadFailedError),
        ("corrupt", pub.ChecksumMismatchError),
        ("truncated", pub.TruncatedDownloadError),
    ],
)
def test_bad_downloads_are_named_errors_and_leave_nothing(
    mirror: _Mirror, tmp_path: Path, mode: str, error: type[Exception]
) -> None:
    mirror.mode = mode
    try:
        with pytest.raises(error):
            pub.get_published("both_dtu_blended", _url(mirror), tmp_path)
    finally:
        mirror.mode = "ok"
    assert _leftovers(tmp_path / "downloads" / "both_dtu_blended") == []
    assert not (tmp_path / "both_dtu_blended").exists()


def test_wrong_pinned_checksum_is_rejected(mirror: _Mirror, tmp_path: Path) -> None:
    good = pub.PUBLISHED["dtu_only"].files[1]
    wrong = pub.PinnedFile(good.name, good.size, "0" * 64)
    dest = tmp_path / good.name
    with pytest.raises(pub.ChecksumMismatchError, match="pinned"):
        pub.download(pub.file_url(_url(mirror), "dtu_only", good.name), dest, wrong)
    assert _leftovers(tmp_path) == []


def test_unknown_name_and_bad_base_are_named_errors(tmp_path: Path) -> None:
    with pytest.raises(pub.UnknownModelError, match="both_dtu_blended"):
        pub.get_published("dtu_blended", pub.DEFAULT_BASE_URL, tmp_path)
    with pytest.raises(pub.BadBaseUrlError, match="file://"):
        pub.get_published("dtu_only", "ftp://example.invalid", tmp_path)
    assert _leftovers(tmp_path) == []
    # The command line: a named error on stderr and a non-zero exit.
    r = subprocess.run(
        [sys.executable, "-m", "cdsmvs.published", "--name", "nope", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2
    assert "UnknownModelError" in r.stderr


def test_file_url_copy(tmp_path: Path) -> None:
    root = require_shared("weights", "official")
    # file://BASE/pretrained/NAME/FILE, with BASE a folder holding pretrained/ -> the shared copy.
    base = tmp_path / "copy"
    (base / "pretrained").mkdir(parents=True)
    (base / "pretrained" / "dtu_only").symlink_to(root / "dtu_only")
    out = pub.get_published("dtu_only", base.as_uri(), tmp_path / "out", download_only=True)
    assert (out / "checkpoint-epoch24.pth").stat().st_size == pub.PUBLISHED["dtu_only"].files[0].size
    with pytest.raises(pub.DownloadFailedError):
        pub.get_published("both_dtu_blended", base.as_uri(), tmp_path / "out", download_only=True)


def _official_export(tmp_path: Path) -> Path:
    """`make official-models`' folder, or the same export made here when it was not built."""
    built = REPO / "build" / "official"
    if (built / "manifest.json").is_file():
        return built
    ckpt = require_shared("weights", "official", "both_dtu_blended", "cds_mvsnet.ckpt")
    out = tmp_path / "official"
    subprocess.run(
        [sys.executable, "-m", "cdsmvs.export", "--checkpoint", str(ckpt), "--out", str(out)],
        check=True,
        timeout=1800,
    )
    return out


def test_make_published_models_equals_official_models(mirror: _Mirror, tmp_path: Path) -> None:
    mirror.mode = "ok"
    official = _official_export(tmp_path)
    out = tmp_path / "published"
    env = {**os.environ, "VENV": str(Path(sys.executable).parent.parent)}
    r = subprocess.run(
        [
            "make",
            "--no-print-directory",
            "-C",
            str(REPO),
            "published-models",
            f"VENV={env['VENV']}",
            f"PUBLISHED_URL={_url(mirror)}",
            f"PUBLISHED_OUT={out}",
        ],
        capture_output=True,
        text=True,
        timeout=1800,
        env=env,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    models = out / "both_dtu_blended"
    assert f"--models {models}" in r.stdout
    want = json.loads((official / "manifest.json").read_text())
    got = json.loads((models / "manifest.json").read_text())
    assert got == want
    for entry in want["graphs"].values():
        a = (official / entry["file"]).read_bytes()
        b = (models / entry["file"]).read_bytes()
        assert a == b, entry["file"]
    assert any(p.endswith("/pretrained/both_dtu_blended/cds_mvsnet.ckpt") for p in mirror.requests)


@pytest.mark.parametrize(
    ("mode", "match"), [("silent", "did not answer|sent nothing"), ("trickle", "too slow")]
)
def test_a_silent_or_trickling_server_is_given_up(
    mirror: _Mirror, tmp_path: Path, mode: str, match: str
) -> None:
    good = pub.PUBLISHED["dtu_only"].files[0]
    mirror.mode = mode
    start = time.monotonic()
    try:
        with pytest.raises(pub.TooSlowError, match=match):
            pub.download(
                pub.file_url(_url(mirror), "dtu_only", good.name), tmp_path / good.name, good, window=1.0
            )
    finally:
        mirror.mode = "ok"
    assert time.monotonic() - start < 4.0
    assert _leftovers(tmp_path) == []


def test_the_deadline_bounds_a_download_above_the_minimum_rate(mirror: _Mirror, tmp_path: Path) -> None:
    good = pub.PUBLISHED["dtu_only"].files[0]
    mirror.mode = "trickle"
    try:
        with pytest.raises(pub.TooSlowError, match="deadline"):
            pub.download(
                pub.file_url(_url(mirror), "dtu_only", good.name),
                tmp_path / good.name,
                good,
                deadline=1.0,
                min_rate=0.1,
                window=0.5,
            )
    finally:
        mirror.mode = "ok"
    assert _leftovers(tmp_path) == []


def test_stale_part_files_of_dead_processes_are_removed(mirror: _Mirror, tmp_path: Path) -> None:
    # A download killed midway (SIGKILL) leaves its .part file.
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    pid = int(dead.stdout)
    stale = tmp_path / f".config.json.{pid}.abcd.part"
    stale.write_bytes(b"partial")
    mine = tmp_path / f".config.json.{os.getpid()}.efgh.part"
    mine.write_bytes(b"being written")
    mirror.mode = "ok"
    good = pub.PUBLISHED["dtu_only"].files[1]
    pub.download(pub.file_url(_url(mirror), "dtu_only", good.name), tmp_path / good.name, good)
    assert not stale.exists() and mine.exists()


def test_outputs_are_readable_by_others(mirror: _Mirror, tmp_path: Path) -> None:
    mirror.mode = "ok"
    old = os.umask(0o077)
    try:
        folder = pub.get_published("dtu_only", _url(mirror), tmp_path / "out", download_only=True)
    finally:
        os.umask(old)
    assert stat.S_IMODE(folder.stat().st_mode) == 0o755
    for p in folder.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o644, p


@pytest.mark.parametrize("kind", ["file", "symlink", "unwritable"])
def test_a_bad_output_is_a_named_error_with_status_2(tmp_path: Path, kind: str) -> None:
    out = tmp_path / "out"
    if kind == "file":
        out.write_text("x")
    elif kind == "symlink":
        (tmp_path / "elsewhere").mkdir()
        out.symlink_to(tmp_path / "elsewhere")
    else:
        out = Path("/proc/cdsmvs-published")  # refused to everyone, root included
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "cdsmvs.published",
            "--name",
            "dtu_only",
            "--base-url",
            "http://127.0.0.1:9",
            "--out",
            str(out),
            "--download-only",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2, r.stderr
    assert "OutputError" in r.stderr and "Traceback" not in r.stderr, r.stderr
