"""Fusion against scene size: the bounded-memory `cdsmvs-run fuse` (K neighbours, views streamed
from the store) and today's all-views in-memory fusion (`fuse --all-views`, the one-shot run's).

Makes (once) a synthetic depth store of the largest view count at 1600x1200
(``cargo run --release --example synthetic_store``), then fuses its first N views for each N and
prints one JSON line per run (wall seconds, peak RSS of the process, points) and a Markdown table.
The all-views runs get an address-space limit (``--all-views-limit-gb``) so that running out of
memory ends that process, not the machine.

    python scripts/bench_fuse_scale.py --root build/bench_fuse --views 49,100,200,500
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def measured(cmd: list[str], limit_bytes: int | None) -> tuple[int, float, float, str]:
    """Run ``cmd`` (under ``prlimit --as`` when limited); returns (exit code, seconds, peak RSS in MB,
    last stderr line)."""
    if limit_bytes:
        cmd = ["prlimit", f"--as={limit_bytes}", "--", *cmd]
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE)
    assert proc.stderr is not None
    err = proc.stderr.read().decode(errors="replace")
    _, status, usage = os.wait4(proc.pid, 0)
    secs = time.perf_counter() - t
    lines = [ln for ln in err.splitlines() if ln.strip()]
    return (
        os.waitstatus_to_exitcode(status),
        secs,
        usage.ru_maxrss / 1024,
        lines[-1] if lines else "",
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--root",
        type=Path,
        default=ROOT / "build" / "bench_fuse",
        help="where the store goes",
    )
    ap.add_argument("--views", default="49,100,200,500")
    ap.add_argument("--size", default="1600x1200")
    ap.add_argument(
        "--exe", type=Path, default=ROOT / "target" / "release" / "cdsmvs-run"
    )
    ap.add_argument(
        "--generator",
        type=Path,
        default=ROOT / "target" / "release" / "examples" / "synthetic_store",
    )
    ap.add_argument("--threads", default="0")
    ap.add_argument("--fuse-args", default="", help="extra options for both fusions")
    ap.add_argument("--all-views-limit-gb", type=float, default=10.0)
    ap.add_argument(
        "--skip-all-views-above",
        type=int,
        default=0,
        help="do not run all-views past N views",
    )
    a = ap.parse_args(argv)
    counts = [int(v) for v in a.views.split(",")]
    if not (a.root / "store" / "store.json").is_file():
        subprocess.run(
            [str(a.generator), str(a.root), str(max(counts)), a.size], check=True
        )
    scene, store = a.root / "scene", a.root / "store"
    out = a.root / "bench.ply"
    rows = []
    for n in counts:
        refs = ",".join(str(i) for i in range(n))
        base = [
            str(a.exe),
            "fuse",
            str(scene),
            "--work",
            str(store),
            "--out",
            str(out),
            "--refs",
            refs,
        ]
        base += ["--threads", a.threads, "-q", *a.fuse_args.split()]
        for mode in ("neighbours", "all-views"):
            if (
                mode == "all-views"
                and a.skip_all_views_above
                and n > a.skip_all_views_above
            ):
                continue
            cmd = base + (["--all-views"] if mode == "all-views" else [])
            limit = (
                int(a.all_views_limit_gb * (1 << 30)) if mode == "all-views" else None
            )
            rc, secs, rss, err = measured(cmd, limit)
            row = {
                "views": n,
                "fusion": mode,
                "status": rc,
                "seconds": round(secs, 1),
                "peak_rss_mb": round(rss),
            }
            if rc == 0:
                head = out.read_bytes()[:300].decode(errors="replace")
                row["points"] = int(head.split("element vertex ")[1].split()[0])
            else:
                name = signal.Signals(-rc).name if rc < 0 else f"exit {rc}"
                row["error"] = f"{name}: {err}"
                if limit:
                    row["limit_gb"] = a.all_views_limit_gb
            print(json.dumps(row), flush=True)
            rows.append(row)
    print(
        "\n| views | fusion | seconds | peak RSS (MB) | points |\n|---|---|---|---|---|"
    )
    for r in rows:
        pts = r.get("points", f"failed ({r.get('error', '').strip()})")
        print(
            f"| {r['views']} | {r['fusion']} | {r['seconds']} | {r['peak_rss_mb']} | {pts} |"
        )
    out.unlink(missing_ok=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
