"""``python -m cdsmvs.published``: the paper's published weights, downloaded, checked and exported.

The authors publish three checkpoints in their repository under ``pretrained/NAME/``. This module
downloads one of them from ``BASE/pretrained/NAME/FILE`` (``BASE`` defaults to the repository's
raw-file address; a mirror or a ``file://`` copy works too), checks every file against the
SHA-256 pinned below, and exports the checkpoint with the project's own exporter
(``python -m cdsmvs.export``) into ``OUT/NAME/``, the folder to give ``cdsmvs-run --models``.

Downloads go to a temporary file beside the final one and are renamed only once their size and
checksum are right, so a failed, partial or wrong download never leaves a file under the final
name. The export is written to a temporary folder and renamed the same way. Temporary names carry
the writing process's id, and those of processes that no longer run (a killed download) are
removed by the next run. A download is given up, with a named error, when it passes its overall
deadline or when a window of ``WINDOW_S`` seconds brings less than ``MIN_RATE`` bytes per second
(a server that stops sending, or trickles). What is written is readable by others (folders 0755,
files 0644). Without torch, ``cdsmvs-run models get NAME`` makes the same set in Rust.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from http.client import IncompleteRead
from pathlib import Path

DEFAULT_BASE_URL = "https://raw.githubusercontent.com/TruongKhang/cds-mvsnet/main"
DEFAULT_NAME = "both_dtu_blended"
DEFAULT_OUT = Path("build/published")
#: Seconds one file may take in all.
DEADLINE_S = 600.0
#: Bytes per second each window of ``WINDOW_S`` seconds must bring (and the longest silence).
MIN_RATE = 4096
WINDOW_S = 30.0


@dataclass(frozen=True)
class PinnedFile:
    name: str
    size: int
    sha256: str


@dataclass(frozen=True)
class Published:
    """One published checkpoint: its files under ``pretrained/NAME/`` and which one is the weights."""

    name: str
    checkpoint: str
    files: tuple[PinnedFile, ...]


PUBLISHED: dict[str, Published] = {
    p.name: p
    for p in (
        Published(
            "both_dtu_blended",
            "cds_mvsnet.ckpt",
            (
                PinnedFile(
                    "cds_mvsnet.ckpt",
                    4088138,
                    "741c34aeef53a2a6a3a8a0dc50d105b0f6bd7ad14d6288bca5ca4cd18ac4be43",
                ),
                PinnedFile(
                    "config.json", 2350, "0b622b5c1a112352f6f69fafe8caa130af0c45942a13e486fc55a17072d40a65"
                ),
            ),
        ),
        Published(
            "dtu_only",
            "checkpoint-epoch24.pth",
            (
                PinnedFile(
                    "checkpoint-epoch24.pth",
                    4087882,
                    "b4d9cae57b1f7771922046a253e1119c274e1865ca2116b74d183d3c0443c1bf",
                ),
                PinnedFile(
                    "config.json", 1825, "0491697453d840b6c2312bfcf2d3d64e59c5814c581bf95487ba8f53f1aa7529"
                ),
            ),
        ),
        Published(
            "fine_tuning_on_blended",
            "cds_mvsnet.ckpt",
            (
                PinnedFile(
                    "cds_mvsnet.ckpt",
                    4083210,
                    "26ceba0052599c24060903fc1e2b3ae932645a3b0057c1ceeb7ebde7744d9b95",
                ),
                PinnedFile(
                    "config.json", 1851, "5f87190ba7aa574903f2688293d9b685c42baecb2104af7c9989ae70f8266a1d"
                ),
            ),
        ),
    )
}


class PublishedError(RuntimeError):
    """Getting the published weights failed; the message says what and what to do."""


class UnknownModelError(PublishedError):
    """A name that is not one of the published checkpoints."""


class BadBaseUrlError(PublishedError):
    """A base URL that is not http(s):// or file://."""


class DownloadFailedError(PublishedError):
    """The server or file could not be read (HTTP error, no connection, missing file)."""


class TruncatedDownloadError(PublishedError):
    """Fewer (or more) bytes arrived than the pinned size."""


class ChecksumMismatchError(PublishedError):
    """The file arrived whole but its SHA-256 is not the pinned one."""


class TooSlowError(PublishedError):
    """The server stopped sending, trickled under the minimum rate or passed the deadline."""


class OutputError(PublishedError):
    """An output folder that is a file, a symbolic link or cannot be written."""


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _temp_pid(name: str) -> int | None:
    """The writer's process id of a temporary name ``.BASE.PID.XXXX[.part]``, else None."""
    if not name.startswith("."):
        return None
    parts = name[1:].removesuffix(".part").split(".")
    if len(parts) < 3 or not parts[-2].isdigit():
        return None
    return int(parts[-2])


def remove_stale_temps(folder: Path) -> list[Path]:
    """Removes the temporary files and folders of this module's writers that no longer run."""
    removed: list[Path] = []
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        pid = _temp_pid(p.name)
        if pid is None or _alive(pid):
            continue
        with contextlib.suppress(OSError):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
            removed.append(p)
    return removed


def output_folder(path: Path) -> Path:
    """Creates ``path`` (0755) after checking it is not a file or a symbolic link and can be written."""
    for p in [path, *path.parents]:
        if p.is_symlink():
            raise OutputError(f"{p}: is a symbolic link; give a real folder with --out")
        if p.exists() and not p.is_dir():
            raise OutputError(f"{p}: is a file, not a folder; give another --out")
        if p.exists():
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{path}: cannot be created ({e.strerror}); give a writable --out") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: cannot be written; give a writable --out")
    return path


def _make_readable(folder: Path) -> None:
    os.chmod(folder, 0o755)
    for p in folder.rglob("*"):
        os.chmod(p, 0o755 if p.is_dir() else 0o644)


def lookup(name: str) -> Published:
    try:
        return PUBLISHED[name]
    except KeyError:
        known = ", ".join(sorted(PUBLISHED))
        raise UnknownModelError(f"unknown published model {name!r}; choose one of: {known}") from None


def file_url(base_url: str, name: str, file: str) -> str:
    base = base_url.rstrip("/")
    if not base.startswith(("http://", "https://", "file://")):
        raise BadBaseUrlError(
            f"base URL {base_url!r} is neither http(s):// nor file://; give e.g. "
            f"{DEFAULT_BASE_URL} or file:///path/to/a/copy (files at BASE/pretrained/NAME/FILE)"
        )
    return f"{base}/pretrained/{name}/{file}"


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def download(
    url: str,
    dest: Path,
    pinned: PinnedFile,
    deadline: float = DEADLINE_S,
    min_rate: float = MIN_RATE,
    window: float = WINDOW_S,
) -> Path:
    """Fetch ``url`` into ``dest`` atomically, checking the pinned size and SHA-256.

    Nothing is left under ``dest`` (nor a temporary file beside it) unless the file is right.
    """
    output_folder(dest.parent)
    remove_stale_temps(dest.parent)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dest.name}.{os.getpid()}.", suffix=".part", dir=dest.parent)
    tmp = Path(tmp_name)
    try:
        h = hashlib.sha256()
        received = 0
        start = window_start = time.monotonic()
        window_bytes = 0
        try:
            with (
                os.fdopen(fd, "wb") as out,
                urllib.request.urlopen(url, timeout=min(window, deadline)) as resp,
            ):
                while True:
                    chunk = resp.read1(1 << 16)
                    now = time.monotonic()
                    if now - start > deadline:
                        raise TooSlowError(
                            f"{url}: not finished within the deadline of {deadline:.0f} s; try again"
                        )
                    window_bytes += len(chunk)
                    if now - window_start >= window:
                        rate = window_bytes / (now - window_start)
                        if rate < min_rate:
                            raise TooSlowError(
                                f"{url}: too slow: {rate:.0f} bytes/s over the last "
                                f"{now - window_start:.0f} s, under the minimum of {min_rate:.0f}; "
                                "try again later or use a mirror"
                            )
                        window_start, window_bytes = now, 0
                    if not chunk:
                        break
                    received += len(chunk)
                    if received > pinned.size:
                        raise TruncatedDownloadError(
                            f"{url}: more than the expected {pinned.size} bytes arrived; the mirror holds "
                            f"another file: point PUBLISHED_URL at a copy of the authors' pretrained/ folder"
                        )
                    h.update(chunk)
                    out.write(chunk)
                out.flush()
                os.fsync(out.fileno())
        except IncompleteRead as e:
            raise TruncatedDownloadError(
                f"{url}: the connection closed after {received + len(e.partial)} of {pinned.size} bytes; "
                "run the command again (a partial download is never kept)"
            ) from None
        except TimeoutError:
            raise TooSlowError(
                f"{url}: the server sent nothing for {min(window, deadline):.0f} s; "
                "try again later or use a mirror"
            ) from None
        except urllib.error.HTTPError as e:
            raise DownloadFailedError(
                f"{url}: HTTP {e.code} {e.reason}; check PUBLISHED_URL (files at BASE/pretrained/NAME/FILE)"
            ) from None
        except (urllib.error.URLError, OSError) as e:
            if isinstance(e, PublishedError):
                raise
            reason = getattr(e, "reason", e)
            if isinstance(reason, TimeoutError):
                raise TooSlowError(
                    f"{url}: the server did not answer within {min(window, deadline):.0f} s; try again later"
                ) from None
            raise DownloadFailedError(
                f"{url}: could not download ({reason}); check the network or PUBLISHED_URL"
            ) from None
        if received != pinned.size:
            raise TruncatedDownloadError(
                f"{url}: {received} of {pinned.size} bytes arrived; run the command again "
                "(a partial download is never kept)"
            )
        digest = h.hexdigest()
        if digest != pinned.sha256:
            raise ChecksumMismatchError(
                f"{url}: SHA-256 {digest} is not the pinned {pinned.sha256}; the file is not the "
                "published one: use the authors' repository or an unmodified mirror"
            )
        os.chmod(tmp, 0o644)
        os.replace(tmp, dest)
        return dest
    finally:
        tmp.unlink(missing_ok=True)


def fetch(published: Published, base_url: str, downloads: Path) -> dict[str, Path]:
    """Every file of ``published`` under ``downloads`` (kept ones whose checksum is right are reused)."""
    out: dict[str, Path] = {}
    for f in published.files:
        dest = downloads / f.name
        if dest.is_file() and dest.stat().st_size == f.size and sha256_of(dest) == f.sha256:
            out[f.name] = dest
            continue
        out[f.name] = download(file_url(base_url, published.name, f.name), dest, f)
    return out


_STAMP = ".published.json"


def export(published: Published, checkpoint: Path, models_dir: Path, run: Callable[[list[str]], int]) -> Path:
    """Export ``checkpoint`` into ``models_dir`` through a temporary folder renamed at the end."""
    pinned = next(f for f in published.files if f.name == published.checkpoint)
    stamp = models_dir / _STAMP
    if (models_dir / "manifest.json").is_file() and stamp.is_file():
        try:
            if json.loads(stamp.read_text()).get("sha256") == pinned.sha256:
                return models_dir
        except (OSError, ValueError):
            pass
    if models_dir.is_symlink() or (models_dir.exists() and not models_dir.is_dir()):
        raise OutputError(f"{models_dir}: is a file or a symbolic link, not a models folder; remove it")
    output_folder(models_dir.parent)
    remove_stale_temps(models_dir.parent)
    tmp = Path(tempfile.mkdtemp(prefix=f".{models_dir.name}.{os.getpid()}.", dir=models_dir.parent))
    try:
        code = run(["--checkpoint", str(checkpoint), "--out", str(tmp)])
        if code != 0:
            raise PublishedError(f"exporting {checkpoint} failed (exit {code})")
        (tmp / _STAMP).write_text(json.dumps({"name": published.name, "sha256": pinned.sha256}) + "\n")
        _make_readable(tmp)
        if models_dir.exists():
            shutil.rmtree(models_dir)
        os.replace(tmp, models_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return models_dir


def _run_exporter(argv: list[str]) -> int:
    try:
        from .export.cli import main as export_main
    except ImportError as e:  # torch missing: say how to get the small wheel
        raise PublishedError(
            f"the exporter needs PyTorch ({e}); for exporting only, the CPU wheel is enough: "
            "pip install torch --index-url https://download.pytorch.org/whl/cpu"
        ) from None
    return export_main(argv)


def get_published(
    name: str = DEFAULT_NAME,
    base_url: str = DEFAULT_BASE_URL,
    out: Path = DEFAULT_OUT,
    download_only: bool = False,
) -> Path:
    """Download, check and (unless ``download_only``) export; returns the models folder
    (``out/NAME``) or, with ``download_only``, the download folder."""
    published = lookup(name)
    file_url(base_url, name, "")  # validates the base before anything is written
    output_folder(out)
    downloads = output_folder(out / "downloads" / name)
    os.chmod(out / "downloads", 0o755)
    os.chmod(downloads, 0o755)
    files = fetch(published, base_url, downloads)
    if download_only:
        return downloads
    return export(published, files[published.checkpoint], out / name, _run_exporter)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m cdsmvs.published",
        description="Download a published CDS-MVSNet checkpoint, check its SHA-256 and export it "
        "for cdsmvs-run --models.",
    )
    ap.add_argument("--name", default=DEFAULT_NAME, help=f"one of {', '.join(PUBLISHED)}")
    ap.add_argument(
        "--base-url",
        default=DEFAULT_BASE_URL,
        help="where pretrained/NAME/FILE lives (http(s):// or file://)",
    )
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="models go to OUT/NAME")
    ap.add_argument("--download-only", action="store_true", help="download and check, do not export")
    a = ap.parse_args(argv)
    try:
        path = get_published(a.name, a.base_url or DEFAULT_BASE_URL, a.out, a.download_only)
    except PublishedError as e:
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"error: OutputError: {e}; give a writable --out", file=sys.stderr)
        return 2
    if a.download_only:
        print(f"checked {a.name} in {path}")
    else:
        print(f"exported {a.name}; run with:\n--models {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
