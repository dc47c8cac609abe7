"""One `cdsmvs-run fuse` against the same cloud fused in parts on a Dask LocalCluster
(`cdsmvs.distributed.fuse_parts`: `fuse --part K/N` tasks on the workers, `fuse --merge N` here).

Makes (once) a synthetic survey store (``cargo run --release --example synthetic_store``), fuses it
once (wall time, peak RSS), then in ``--parts`` parts on ``--workers`` single-threaded worker
processes (wall time, peak RSS of every part process and of the merge, of each worker and of this
client process), checks the merged PLY equals the one-fuse PLY byte for byte, and prints one JSON
line. The parts' files and records are removed first, so the footprints are measured in the run.

    python scripts/bench_fuse_parts.py --root build/bench_parts --views 2000 --size 640x480 --parts 8
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "python"))


def measured(cmd: list[str]) -> tuple[int, float, float, str]:
    """Runs ``cmd``; (exit code, seconds, peak RSS in MB, stderr)."""
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE)
    assert proc.stderr is not None
    err = proc.stderr.read().decode(errors="replace")
    _, status, usage = os.wait4(proc.pid, 0)
    return (
        os.waitstatus_to_exitcode(status),
        time.perf_counter() - t,
        usage.ru_maxrss / 1024,
        err,
    )


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--root", type=Path, default=ROOT / "build" / "bench_parts")
    ap.add_argument("--views", type=int, default=2000)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--parts", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--threads",
        type=int,
        default=2,
        help="threads of the one fuse (each part gets 1)",
    )
    ap.add_argument(
        "--exe", type=Path, default=ROOT / "target" / "release" / "cdsmvs-run"
    )
    ap.add_argument(
        "--skip-whole",
        action="store_true",
        help="reuse ROOT/whole.ply from an earlier run",
    )
    a = ap.parse_args(argv)
    import distributed
    from cdsmvs.distributed import fuse_parts

    store, scene = a.root / "store", a.root / "scene"
    if not (store / "store.json").is_file():
        maker = ROOT / "target" / "release" / "examples" / "synthetic_store"
        subprocess.run([str(maker), str(a.root), str(a.views), a.size], check=True)
    result: dict[str, object] = {
        "views": a.views,
        "size": a.size,
        "parts": a.parts,
        "workers": a.workers,
    }
    result["uptime_before"] = os.getloadavg()
    whole = a.root / "whole.ply"
    if not a.skip_whole:
        code, secs, rss, err = measured(
            [str(a.exe), "fuse", str(scene), "--work", str(store), "--out", str(whole), "--threads",
             str(a.threads), "-q"]
        )  # fmt: skip
        if code != 0:
            print(err, file=sys.stderr)
            return 1
        result["fuse_seconds"], result["fuse_peak_rss_mb"] = round(secs, 1), round(rss)
    shutil.rmtree(store / "parts", ignore_errors=True)
    logs = a.root / "rss"
    shutil.rmtree(logs, ignore_errors=True)
    logs.mkdir(parents=True)
    # Every cdsmvs-run the parts start goes through /usr/bin/time, which logs its peak RSS.
    wrapper = a.root / "timed-cdsmvs-run"
    wrapper.write_text(
        f'#!/bin/sh\nexec /usr/bin/time -o "{logs}/$$.txt" -f "%M %e %C" "{a.exe}" "$@"\n'
    )
    wrapper.chmod(0o755)
    merged = a.root / "merged.ply"
    with (
        distributed.LocalCluster(
            n_workers=a.workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        t = time.perf_counter()
        parts = fuse_parts(
            client, str(wrapper), scene, store, merged, a.parts, ["--threads", "1"]
        )
        result["parts_seconds"] = round(time.perf_counter() - t, 1)
        worker_rss = client.run(peak_rss_mb)
    result["worker_process_peak_rss_mb"] = sorted(round(v) for v in worker_rss.values())
    result["client_peak_rss_mb"] = round(peak_rss_mb())
    runs = []
    for f in sorted(logs.glob("*.txt")):
        words = f.read_text().split()
        if len(words) >= 2 and words[0].isdigit():
            runs.append(
                (" ".join(words[2:]), round(int(words[0]) / 1024), float(words[1]))
            )
    result["part_runs"] = [
        {
            "peak_rss_mb": r[1],
            "seconds": r[2],
            "what": r[0].split(" --out")[0].split(" fuse ")[-1][-40:],
        }
        for r in runs
    ]
    result["merge"] = [r for r in result["part_runs"] if "--merge" in r["what"]]  # type: ignore[index]
    result["part_points"] = [p.points for p in parts]
    result["part_reference_views"] = [p.reference_views for p in parts]
    result["part_attempts"] = [p.attempts for p in parts]
    result["identical"] = merged.read_bytes() == whole.read_bytes()
    result["uptime_after"] = os.getloadavg()
    print(json.dumps(result))
    return 0 if result["identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
