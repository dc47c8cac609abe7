"""First-picture time and bytes of `cdsmvs-run view` in headless Chromium (docs/viewer.md).

    .venv/bin/python scripts/viewer_first_picture.py PLY [--rounds 3] -- --scene SCENE --depth-dir DIR

Per round: the viewer started afresh (`--cold`: its `PLY.lod` cache removed first), the seconds until it
prints its URL, then a fresh Chromium profile (nothing cached) loads the page in real time
(`--timeout`, no virtual time); the page's `data-first-ms` (milliseconds from the navigation's start to
level 0 drawn and finished on the GPU) and, from the server's request log (`-v`), the bytes sent before
and after the first picture. Software WebGL (SwiftShader): a GPU draws faster.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
REQUEST = re.compile(r"url=(\S+) status=(\d+) bytes=(\d+)")
FIRST = {"/", "/index.html", "/viewer.js", "/viewer.css", "/data/meta.json", "/data/level/0.bin"}


def chromium_dom(chrome: str, url: str, timeout_ms: int) -> str:
    with tempfile.TemporaryDirectory() as profile:
        out = subprocess.run(
            [
                chrome, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--no-first-run", f"--user-data-dir={profile}", "--window-size=1280,800",
                f"--timeout={timeout_ms}", "--dump-dom", url,
            ],
            capture_output=True, text=True, timeout=timeout_ms / 1000 + 60,
        )
    return out.stdout


def one_round(args: argparse.Namespace, extra: list[str]) -> dict:
    if args.cold:
        Path(str(args.ply) + ".lod").unlink(missing_ok=True)
    with tempfile.NamedTemporaryFile("w+", suffix=".log") as log:
        t = time.monotonic()
        proc = subprocess.Popen(
            [str(args.binary), "view", str(args.ply), "--port", "0", "-v", *extra],
            stdout=subprocess.PIPE, stderr=log, text=True,
        )
        try:
            assert proc.stdout is not None
            line = proc.stdout.readline()
            start_s = time.monotonic() - t
            url = line.split()[1]
            dom = chromium_dom(args.chromium, url, args.timeout_ms)
        finally:
            proc.kill()
            proc.wait()
        log.seek(0)
        requests = [(m[1], int(m[2]), int(m[3])) for m in REQUEST.finditer(log.read())]
    status = re.search(r'id="status"([^>]*)>', dom)
    attrs = dict(re.findall(r'data-([a-z-]+)="([^"]*)"', status[1])) if status else {}
    first = sum(b for u, _, b in requests if u in FIRST)
    return {
        "start_to_url_s": round(start_s, 2),
        "first_picture_ms": int(attrs["first-ms"]) if "first-ms" in attrs else None,
        "points_on_screen_at_end": int(attrs.get("points", 0)),
        "errors": int(attrs.get("errors", -1)),
        "bytes_first_picture": first,
        "bytes_total": sum(b for _, _, b in requests),
        "requests": len(requests),
        "uptime": os.popen("uptime").read().strip(),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("ply", type=Path)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--cold", action="store_true", help="remove the PLY's .lod cache before each round")
    p.add_argument("--timeout-ms", type=int, default=20000)
    p.add_argument("--binary", type=Path, default=REPO / "target/release/cdsmvs-run")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    args, extra = p.parse_known_args()
    extra = [e for e in extra if e != "--"]
    for r in range(args.rounds):
        print(json.dumps({"round": r, **one_round(args, extra)}), flush=True)


if __name__ == "__main__":
    main()
