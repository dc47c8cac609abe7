"""A store fused once against the same store fused in N parts and merged (`fuse --part K/N`,
`fuse --merge N`), one process after the other on this machine: wall time and peak RSS of each
run, points per part, and the two clouds compared: counts, byte equality, nearest-neighbour
distances both ways, and pairs of points closer than ``--near`` to each other in each cloud
(doubled points along the cuts would show there).

    python scripts/fuse_parts_compare.py ../shared/data/dtu_scan24 --work build/scan24_store --parts 4
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parent.parent


def read_xyz(path: Path) -> np.ndarray:
    """x, y, z of a binary little-endian PLY as written by cdsmvs-run (27-byte records)."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    rec = np.dtype([("p", "<f4", 3), ("n", "<f4", 3), ("c", "u1", 3)])
    return np.frombuffer(data[end:], dtype=rec)["p"].astype(np.float64)


def measured(cmd: list[str]) -> tuple[float, float, str]:
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE)
    assert proc.stderr is not None
    err = proc.stderr.read().decode(errors="replace")
    _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{err}")
    return time.perf_counter() - t, usage.ru_maxrss / 1024, err


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("scene", type=Path)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--parts", type=int, default=4)
    ap.add_argument("--out", type=Path, default=ROOT / "build" / "parts_compare")
    ap.add_argument(
        "--near",
        type=float,
        default=1e-4,
        help="distance of a doubled point [default: 1e-4]",
    )
    ap.add_argument(
        "--exe", type=Path, default=ROOT / "target" / "release" / "cdsmvs-run"
    )
    ap.add_argument("fuse_options", nargs="*", help="after --: options of every fuse")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(a.work / "parts", ignore_errors=True)
    base = [str(a.exe), "fuse", str(a.scene), "--work", str(a.work), *a.fuse_options]
    res: dict[str, object] = {"load_before": os.getloadavg()}
    whole = a.out / "whole.ply"
    secs, rss, _ = measured([*base, "--out", str(whole), "-q"])
    res["fuse"] = {"seconds": round(secs, 2), "peak_rss_mb": round(rss)}
    parts = []
    for k in range(a.parts):
        secs, rss, _ = measured(
            [*base, "--part", f"{k}/{a.parts}", "--out", str(a.out / f"part{k}.ply")]
        )
        rec = json.loads((a.work / "parts" / f"part-{k}-of-{a.parts}.json").read_text())
        parts.append({"seconds": round(secs, 2), "peak_rss_mb": round(rss), "points": rec["points"],
                      "reference_views": rec["reference_views"], "margin": rec["margin"],
                      "attempts": rec["attempts"]})  # fmt: skip
    res["parts"] = parts
    merged = a.out / "merged.ply"
    secs, rss, _ = measured(
        [*base, "--merge", str(a.parts), "--out", str(merged), "-q"]
    )
    res["merge"] = {"seconds": round(secs, 2), "peak_rss_mb": round(rss)}
    res["identical"] = whole.read_bytes() == merged.read_bytes()
    pa, pb = read_xyz(whole), read_xyz(merged)
    res["points"] = [len(pa), len(pb)]
    da, _ = cKDTree(pb).query(pa, workers=-1)
    db, _ = cKDTree(pa).query(pb, workers=-1)
    both = np.concatenate([da, db])
    res["nn_mm"] = {"mean": float(both.mean()), "max": float(both.max())}
    res["pairs_closer_than_near"] = [
        len(cKDTree(p).query_pairs(a.near)) for p in (pa, pb)
    ]
    res["load_after"] = os.getloadavg()
    print(json.dumps(res))
    return 0 if res["identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
