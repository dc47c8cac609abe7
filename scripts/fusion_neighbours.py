"""How many neighbours `cdsmvs-run fuse` should check: each K against the all-views fusion.

Fuses one depth store (made by ``cdsmvs-run estimate``) with ``--all-views`` and with
``--neighbours K`` for each K, then prints one JSON line per K: points, point-count ratio to
all-views, seconds, and the symmetric nearest-neighbour distance between the two clouds (mean,
median and 90th percentile of each cloud's distances to the other, in scene units; DTU: mm).

    python scripts/fusion_neighbours.py ../shared/data/dtu_scan24 --work STORE --k 1,2,4,6,8,10
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parent.parent


def read_xyz(path: Path) -> np.ndarray:
    """x, y, z of a binary little-endian PLY as written by cdsmvs-run (27 bytes a vertex)."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode()
    n = int(next(line.split()[2] for line in header.splitlines() if line.startswith("element vertex")))
    rec = np.dtype([("xyz", "<f4", 3), ("n", "<f4", 3), ("rgb", "u1", 3)])
    return np.frombuffer(data, dtype=rec, count=n, offset=end)["xyz"].astype(np.float64)


def fuse(exe: Path, scene: Path, work: Path, out: Path, extra: list[str]) -> float:
    t = time.perf_counter()
    cmd = [str(exe), "fuse", str(scene), "--work", str(work), "--out", str(out), "-q", *extra]
    subprocess.run(cmd, check=True)
    return time.perf_counter() - t


def distances(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    da, _ = cKDTree(b).query(a, workers=-1)
    db, _ = cKDTree(a).query(b, workers=-1)
    both = np.concatenate([da, db])
    return {
        "nn_mean": float(both.mean()),
        "nn_median": float(np.median(both)),
        "nn_p90": float(np.percentile(both, 90)),
        "to_all_mean": float(da.mean()),
        "from_all_mean": float(db.mean()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", type=Path)
    ap.add_argument("--work", type=Path, required=True, help="the depth store")
    ap.add_argument("--k", default="1,2,3,4,6,8,10", help="neighbour counts to try")
    ap.add_argument("--exe", type=Path, default=ROOT / "target/release/cdsmvs-run")
    ap.add_argument("--fuse-args", default="", help="extra fuse options, e.g. '--threads 2'")
    a = ap.parse_args(argv)
    extra = a.fuse_args.split()
    with tempfile.TemporaryDirectory() as tmp:
        ref_ply = Path(tmp) / "all.ply"
        secs = fuse(a.exe, a.scene, a.work, ref_ply, ["--all-views", *extra])
        ref = read_xyz(ref_ply)
        print(json.dumps({"k": "all", "points": len(ref), "seconds": round(secs, 2)}), flush=True)
        for k in [int(v) for v in a.k.split(",")]:
            ply = Path(tmp) / f"k{k}.ply"
            secs = fuse(a.exe, a.scene, a.work, ply, ["--neighbours", str(k), *extra])
            pts = read_xyz(ply)
            row = {
                "k": k,
                "points": len(pts),
                "ratio": round(len(pts) / max(len(ref), 1), 4),
                "seconds": round(secs, 2),
            }
            row.update({key: round(v, 4) for key, v in distances(pts, ref).items()})
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
