"""First-picture time and bytes of `cdsmvs-run view` in headless Chromium (docs/viewer.md).

    .venv/bin/python scripts/viewer_first_picture.py PLY [--rounds 3] -- --scene SCENE --depth-dir DIR

Per round: the viewer started afresh (`--cold`: its `PLY.lod` cache removed first), the seconds until it
prints its URL, then a fresh Chromium profile (nothing cached) loads the page in real time
(no virtual time); the milliseconds from the navigation's start to level 0 drawn and finished on the
GPU (the page opened with `#measure` puts them in its title, read from the DevTools target list) and, from the server's request log (`-v`), the bytes sent before
and after the first picture. Software WebGL (SwiftShader): a GPU draws faster.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
REQUEST = re.compile(r"url=(\S+) status=(\d+) bytes=(\d+)")
FIRST = {
    "/",
    "/index.html",
    "/viewer.js",
    "/viewer.css",
    "/data/meta.json",
    "/data/level/0.bin",
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def chromium_first_picture(chrome: str, url: str, timeout_s: float) -> int | None:
    """Milliseconds to the first picture: the page (opened with #measure) puts them in its title,
    read from Chromium's DevTools target list (plain HTTP, no web socket)."""
    port = free_port()
    with tempfile.TemporaryDirectory() as profile:
        proc = subprocess.Popen(
            [
                chrome,
                "--headless",
                "--no-sandbox",
                "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--no-first-run",
                f"--user-data-dir={profile}",
                "--window-size=1280,800",
                f"--remote-debugging-port={port}",
                url + "#measure",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                time.sleep(0.1)
                try:
                    with urllib.request.urlopen(
                        f"http://127.0.0.1:{port}/json", timeout=2
                    ) as r:
                        targets = json.load(r)
                except OSError:
                    continue
                for t in targets:
                    m = re.search(r"first-picture-ms=(\d+)", t.get("title", ""))
                    if m:
                        return int(m[1])
            return None
        finally:
            proc.kill()
            proc.wait()


def one_round(args: argparse.Namespace, extra: list[str]) -> dict:
    if args.cold:
        Path(str(args.ply) + ".lod").unlink(missing_ok=True)
    with tempfile.NamedTemporaryFile("w+", suffix=".log") as log:
        t = time.monotonic()
        proc = subprocess.Popen(
            [str(args.binary), "view", str(args.ply), "--port", "0", "-v", *extra],
            stdout=subprocess.PIPE,
            stderr=log,
            text=True,
        )
        try:
            assert proc.stdout is not None
            line = proc.stdout.readline()
            start_s = time.monotonic() - t
            url = line.split()[1]
            first_ms = chromium_first_picture(
                args.chromium, url, args.timeout_ms / 1000
            )
            time.sleep(1.0)  # the further levels it was fetching
        finally:
            proc.kill()
            proc.wait()
        log.seek(0)
        requests = [(m[1], int(m[2]), int(m[3])) for m in REQUEST.finditer(log.read())]
    first = sum(b for u, _, b in requests if u in FIRST)
    return {
        "start_to_url_s": round(start_s, 2),
        "first_picture_ms": first_ms,
        "bytes_first_picture": first,
        "bytes_total": sum(b for _, _, b in requests),
        "requests": len(requests),
        "uptime": os.popen("uptime").read().strip(),
    }


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("ply", type=Path)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument(
        "--cold",
        action="store_true",
        help="remove the PLY's .lod cache before each round",
    )
    p.add_argument("--timeout-ms", type=int, default=20000)
    p.add_argument("--binary", type=Path, default=REPO / "target/release/cdsmvs-run")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    args, extra = p.parse_known_args()
    extra = [e for e in extra if e != "--"]
    for r in range(args.rounds):
        print(json.dumps({"round": r, **one_round(args, extra)}), flush=True)


if __name__ == "__main__":
    main()
