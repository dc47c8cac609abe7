"""Time `Engine.estimate` from Python against `cdsmvs-run` on the same views, alternating rounds.

    python bindings/python/scripts/compare_cli.py [--rounds 3] [--views 5] [--max-size 640]

Prints per round the median seconds per depth map: the engine's own estimate time (the `seconds`
that `cdsmvs-run -v` logs per view, `Estimate.timings["total"]` in Python), and in Python also the
wall time of the `estimate` call (image loading and resizing included); then whether the depth
maps are bit-identical.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

import cdsmvs_engine as ce

REPO = Path(__file__).resolve().parents[3]


def read_pfm(path: Path) -> np.ndarray:
    header, rest = path.read_bytes().split(b"\n", 1)
    dims, rest = rest.split(b"\n", 1)
    scale, raw = rest.split(b"\n", 1)
    w, h = (int(v) for v in dims.split())
    dtype = "<f4" if float(scale) < 0 else ">f4"
    return np.frombuffer(raw, dtype=dtype, count=w * h).reshape(h, w)[::-1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", type=Path, default=REPO / "examples" / "synthetic")
    ap.add_argument("--models", type=Path, default=REPO / "models")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--max-size", type=int, default=640)
    args = ap.parse_args()
    exe = REPO / "target" / "release" / "cdsmvs-run"
    env = dict(os.environ, ORT_DYLIB_PATH=ce.find_onnxruntime() or "")
    scene = ce.Scene.open(args.scene)
    engine = ce.Engine(args.models, views=args.views, max_size=args.max_size)
    engine.estimate(scene, 0)  # warm-up, as the command's first view is
    identical = True
    for r in range(args.rounds):
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [str(exe), str(args.scene), "--models", str(args.models), "--views", str(args.views),
                   "--max-size", str(args.max_size), "--depth-dir", f"{tmp}/d", "--out", f"{tmp}/f.ply",
                   "--disp-thresh", "0.5", "-v", "-q"]
            t0 = time.perf_counter()
            done = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
            cli_wall = time.perf_counter() - t0
            log = re.sub(r"\x1b\[[0-9;]*m", "", done.stderr)
            cli = [float(m) for m in re.findall(r"depth map .*?seconds=([0-9.]+)", log)]
            walls, totals = [], []
            for i in range(len(scene)):
                t0 = time.perf_counter()
                est = engine.estimate(scene, i)
                walls.append(time.perf_counter() - t0)
                totals.append(est.timings["total"])
                identical &= bool(np.array_equal(est.depth, read_pfm(Path(tmp) / "d" / f"{est.name}.pfm")))
        print(f"round {r}: cdsmvs-run estimate {statistics.median(cli):.3f} s/view "
              f"(process {cli_wall:.2f} s for {len(cli)} views); python estimate "
              f"{statistics.median(totals):.3f} s/view, estimate() call {statistics.median(walls):.3f} s")
    print(f"depth maps bit-identical to cdsmvs-run's PFMs: {identical}")


if __name__ == "__main__":
    main()
