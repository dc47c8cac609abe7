#!/usr/bin/env python3
"""End-to-end benchmark: the PyTorch reference pipeline against the Rust engine, in one run.

``scripts/bench_vs_pytorch.py [SCENE] [--views 5 --size 640x512 --refs 4 --threads 2 --rounds 1]
[--device cpu|cuda[:N]|tensorrt[:N]|openvino] [--backend auto|native|onnx] [--warp auto|host|graph]
[--cpu-level auto|avx512|avx2|portable] [--precision fp32|bf16] [--conv fast|direct|both]
[--torch-device D]``

Both sides get the same scene, reference views, weights (the published checkpoint and its ONNX
export in ``build/official``), interval scale and thread count. Each runs as its own process under
``/usr/bin/time -v`` (peak RSS measured from outside; falls back to polling ``/proc/PID/status``
``VmHWM`` when ``time`` is missing). Prints one JSON line:

- ``torch_s``/``rust_s``: median seconds per depth map over the reference views after the first
  (warm-up) of every round. With ``--rounds N`` each side runs N times, alternating which goes
  first, so that a drift of the machine's speed (a shared host) affects both alike. The reference times each view from loading its images to the depth map
  (``timings.json``); for the engine the same span is the gap between consecutive "depth map" log
  lines (loading, network, writing outputs), and ``rust_estimate_s`` is the estimate alone.
- ``torch_rss_mb``/``rust_rss_mb``: peak resident set size of each process (largest over rounds).
- ``rust_breakdown_s``: median seconds per view of each part of the engine's estimate (its
  debug log's "estimate timings": features, warp, visibility, regularisation, refine, total) and
  of loading the view's images (``load``).
- ``time_ratio`` = rust/torch, ``rss_ratio`` = rust/torch.
- ``parity``: max, 99th and 99.9th percentile of |depth difference| in depth intervals, over all
  pixels of all reference views.
- ``loadavg``: ``/proc/loadavg`` before and after every run.
- ``device``/``backend``/``warp``/``cpu_level``/``torch_device``: where each side ran. ``--device``,
  ``--backend``, ``--warp`` (``graph``: the device path, the stages as graphs on the device) and
  ``--cpu-level`` pass through to the engine; the reference runs on ``--torch-device`` (default: the same GPU when
  ``--device`` names one, else the CPU), so a GPU run compares both sides on the same GPU.

``--precision bf16`` runs the engine twice per round, fp32 and bf16 (``--precision bf16``; CPUs with
AVX512_BF16), alternating with the reference, and prints two JSON lines from the same runs: the fp32
one, then the bf16 one with ``speedup_vs_fp32`` (fp32 ``rust_s`` / bf16 ``rust_s``),
``estimate_speedup_vs_fp32``, ``rss_vs_fp32`` and ``parity_vs_fp32`` (|bf16 - fp32| depth in
intervals). Each line has ``precision``.

``--conv both`` likewise runs the engine with ``--conv direct`` and ``--conv fast`` per round and
prints the direct line, then the fast one with ``speedup_vs_direct``, ``estimate_speedup_vs_direct``,
``rss_vs_direct`` and ``parity_vs_direct``; ``--conv fast|direct`` passes one through. Each line
has ``conv``.

Run from the repository root (``make bench`` does); paths default relative to it.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))

from cdsmvs.io import base_depth_range, read_cam, read_pfm

DEFAULT_SCENE = ROOT / "../shared/data/dtu_scan24"
DEFAULT_CKPT = ROOT / "../shared/weights/official/both_dtu_blended/cds_mvsnet.ckpt"
TIME = "/usr/bin/time"


def loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[0:3])
    except OSError:
        return "?"


def _vm_hwm_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def run_measured(
    cmd: list[str], env: dict[str, str], log: Path
) -> tuple[float, int, str]:
    """Run ``cmd``; returns (wall seconds, peak RSS in kB, stderr text)."""
    use_time = os.access(TIME, os.X_OK)
    full = [TIME, "-v", *cmd] if use_time else cmd
    t0 = time.perf_counter()
    with open(log, "w") as err:
        proc = subprocess.Popen(
            full, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=err
        )
        peak = 0
        if not use_time:
            while proc.poll() is None:
                peak = max(peak, _vm_hwm_kb(proc.pid) or 0)
                time.sleep(0.05)
        rc = proc.wait()
    wall = time.perf_counter() - t0
    text = log.read_text()
    if rc != 0:
        sys.stderr.write(text[-4000:])
        raise SystemExit(f"error: {' '.join(cmd[:3])} ... exited with {rc} (log {log})")
    if use_time:
        m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", text)
        if not m:
            raise SystemExit(f"error: no peak RSS in {log}")
        peak = int(m.group(1))
    return wall, peak, text


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_TS = re.compile(r"^(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(?:\.\d+)?)Z?\s")


def _timestamp(line: str) -> float | None:
    m = _TS.match(line)
    if not m:
        return None
    s = m.group(1)
    if "." in s:
        head, frac = s.split(".")
        s = f"{head}.{frac[:6]}"
        fmt = "%Y-%m-%dT%H:%M:%S.%f"
    else:
        fmt = "%Y-%m-%dT%H:%M:%S"
    return datetime.strptime(s, fmt).replace(tzinfo=UTC).timestamp()


def engine_view_times(log: str) -> tuple[dict[str, float], dict[str, float]]:
    """Per view: (estimate seconds from the log, wall seconds since the previous log line)."""
    est: dict[str, float] = {}
    wall: dict[str, float] = {}
    prev: float | None = None
    for line in _ANSI.sub("", log).splitlines():
        ts = _timestamp(line)
        if "depth map" in line and "seconds=" in line:
            view = re.search(r"view=(\S+)", line)
            secs = re.search(r"seconds=([0-9.eE+-]+)", line)
            if view and secs:
                name = view.group(1)
                est[name] = float(secs.group(1))
                if ts is not None and prev is not None:
                    wall[name] = ts - prev
        if ts is not None and ("depth map" in line or "models" in line):
            prev = ts
    return est, wall


_PARTS = ("features", "warp", "visibility", "regularisation", "refine", "total")


def breakdown(log: str) -> dict[str, list[float]]:
    """Per part of the estimate, its seconds in each view (the engine's "estimate timings" lines)."""
    out: dict[str, list[float]] = {}
    for line in _ANSI.sub("", log).splitlines():
        if "estimate timings" in line:
            parts = _PARTS
        elif "engine: problem" in line:
            parts = ("load",)
        else:
            continue
        for part in parts:
            key = "seconds" if part == "load" else part
            m = re.search(rf"\b{key}=([0-9.eE+-]+)", line)
            if m:
                out.setdefault(part, []).append(float(m.group(1)))
    return out


def percentiles(err: np.ndarray) -> dict[str, float]:
    return {
        "max": float(err.max()),
        "p99": float(np.percentile(err, 99)),
        "p99_9": float(np.percentile(err, 99.9)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", type=Path, default=DEFAULT_SCENE)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument(
        "--size", default="640x512", help="network size WxH (multiples of 64)"
    )
    ap.add_argument(
        "--refs",
        default="4",
        help="a count N (views 0..N-1) or a comma list of view ids",
    )
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--interval-scale", type=float, default=1.06)
    ap.add_argument("--checkpoint", type=Path, default=DEFAULT_CKPT)
    ap.add_argument("--models", type=Path, default=ROOT / "build/official")
    ap.add_argument("--engine", type=Path, default=ROOT / "target/release/cdsmvs-run")
    ap.add_argument("--python", default=str(ROOT / ".venv/bin/python"))
    ap.add_argument(
        "--keep", type=Path, default=None, help="keep both sides' outputs here"
    )
    ap.add_argument(
        "--only", choices=["torch", "rust"], default=None, help="run one side only"
    )
    ap.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="runs of each side, alternating which goes first (medians over all)",
    )
    ap.add_argument("--device", default="cpu", help="the engine's --device")
    ap.add_argument("--backend", default="auto", help="the engine's --backend")
    ap.add_argument("--warp", default="auto", help="the engine's --warp (auto, host or graph)")
    ap.add_argument("--cpu-level", default="auto", help="the engine's --cpu-level")
    ap.add_argument(
        "--precision",
        choices=["fp32", "bf16"],
        default="fp32",
        help="bf16: also run the engine with --precision bf16 (alternating) and print both lines",
    )
    ap.add_argument(
        "--conv",
        choices=["fast", "direct", "both"],
        default="fast",
        help="the engine's --conv; both: run direct and fast (alternating) and print both lines",
    )
    ap.add_argument(
        "--torch-device",
        default=None,
        help="the reference's torch device (default: cuda:N for --device cuda:N/tensorrt:N, else cpu)",
    )
    a = ap.parse_args(argv)
    if a.torch_device is None:
        kind, _, index = a.device.partition(":")
        a.torch_device = (
            f"cuda:{index or 0}" if kind in ("cuda", "gpu", "tensorrt", "trt") else "cpu"
        )

    refs = (
        [int(r) for r in a.refs.split(",") if r]
        if "," in a.refs
        else list(range(int(a.refs)))
    )
    if not refs:
        raise SystemExit("error: --refs names no view")
    if len(refs) < 3:
        # The engine's run fuses its depth maps too, and with fewer than 3 views the default fusion
        # (--num-consistent 2) keeps no point, which cdsmvs-run reports as an error.
        raise SystemExit("error: --refs needs 3 or more views (the engine's run fuses them; give e.g. --refs 3)")
    ref_text = ",".join(str(r) for r in refs)
    for p, what in ((a.scene / "pair.txt", "scene"), (a.checkpoint, "checkpoint")):
        if not p.is_file():
            raise SystemExit(f"error: {what} file {p} not found")
    if a.only != "torch" and not a.engine.is_file():
        raise SystemExit(f"error: {a.engine} not found; run `cargo build --release`")
    if a.only != "torch" and not (a.models / "manifest.json").is_file():
        raise SystemExit(
            f"error: {a.models}/manifest.json not found; run `make official-models`"
        )

    tmp_ctx = (
        tempfile.TemporaryDirectory(prefix="cdsmvs-bench-") if a.keep is None else None
    )
    work = Path(tmp_ctx.name) if tmp_ctx else a.keep
    work.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    threads = str(a.threads)
    # The same thread count everywhere either side could spawn threads.
    env.update(
        OMP_NUM_THREADS=threads, MKL_NUM_THREADS=threads, RAYON_NUM_THREADS=threads
    )
    result: dict[str, object] = {
        "scene": str(a.scene.resolve()),
        "size": a.size,
        "views": a.views,
        "refs": refs,
        "threads": a.threads,
        "device": a.device,
        "backend": a.backend,
        "warp": a.warp,
        "cpu_level": a.cpu_level,
        "torch_device": a.torch_device,
    }
    loads = [loadavg()]

    names = [str(r) for r in refs]

    def run_torch(rnd: int) -> tuple[list[float], float, float]:
        tout = work / "torch"
        cmd = [
            a.python, "-m", "cdsmvs.reference", str(a.scene), "--out", str(tout), "--size", a.size,
            "--views", str(a.views), "--refs", ref_text, "--checkpoint", str(a.checkpoint),
            "--threads", threads, "--interval-scale", str(a.interval_scale),
            "--device", a.torch_device,
        ]  # fmt: skip
        tenv = dict(
            env,
            PYTHONPATH=str(ROOT / "python") + os.pathsep + env.get("PYTHONPATH", ""),
        )
        wall, rss, _ = run_measured(cmd, tenv, work / f"torch{rnd}.log")
        times = json.loads((tout / "timings.json").read_text())["seconds_per_view"]
        return [times[f"{r:08d}"] for r in refs], rss / 1024, wall

    def conv_of(variant: str) -> str:
        """The --conv of a variant (``fp32-direct``: direct; else --conv, fast for both)."""
        if variant.endswith("-direct"):
            return "direct"
        return "fast" if a.conv == "both" else a.conv

    def run_rust(
        rnd: int, variant: str
    ) -> tuple[list[float], list[float], float, float, dict[str, list[float]]]:
        precision = variant.removesuffix("-direct")
        rout = work / ("rust" if variant == "fp32" else f"rust-{variant}")
        cmd = [
            str(a.engine), str(a.scene), "--models", str(a.models), "--size", a.size,
            "--views", str(a.views), "--refs", ref_text, "--depth-dir", str(rout),
            "--out", str(work / "fused.ply"), "--interval-scale", str(a.interval_scale),
            "--threads", threads, "--device", a.device, "--backend", a.backend, "--warp", a.warp,
            "--cpu-level", a.cpu_level, "--precision", precision, "--conv", conv_of(variant), "-q",
        ]  # fmt: skip
        renv = dict(
            env,
            RUST_LOG="cdsmvs=info,cdsmvs::engine=debug,cdsmvs_run=info",
            NO_COLOR="1",
        )
        log_path = work / f"rust-{variant}{rnd}.log"
        wall, rss, log = run_measured(cmd, renv, log_path)
        est, gaps = engine_view_times(log)
        if any(n not in est for n in names):
            raise SystemExit(f"error: the engine log {log_path} lacks per-view timings")
        return (
            [gaps.get(n, est[n]) for n in names],
            [est[n] for n in names],
            rss / 1024,
            wall,
            breakdown(log),
        )

    def after_warmup(per_round: list[list[float]]) -> list[float]:
        """Every round's per-view times but its first view (the process's warm-up)."""
        return [
            t for times in per_round for t in (times[1:] if len(times) > 1 else times)
        ]

    precisions = ["fp32"] if a.precision == "fp32" else ["fp32", a.precision]
    if a.conv == "both":
        precisions = ["fp32-direct", *precisions]
    first = precisions[0]
    sides = ["torch"] if a.only in (None, "torch") else []
    if a.only in (None, "rust"):
        sides += [f"rust-{p}" for p in precisions]
    tt: list[list[float]] = []
    gg: dict[str, list[list[float]]] = {p: [] for p in precisions}
    ee: dict[str, list[list[float]]] = {p: [] for p in precisions}
    parts: dict[str, dict[str, list[float]]] = {p: {} for p in precisions}
    rss_of: dict[str, float] = {}
    wall_of: dict[str, float] = {}
    for rnd in range(a.rounds):
        # Alternate the order of the sides, so a drift of the machine's speed affects all alike.
        for side in sides if rnd % 2 == 0 else sides[::-1]:
            if side == "torch":
                times, rss, wall = run_torch(rnd)
                tt.append(times)
                result["torch_rss_mb"] = max(
                    rss, float(result.get("torch_rss_mb", 0.0))
                )  # type: ignore[arg-type]
                result["torch_wall_s"] = wall
            else:
                p = side.removeprefix("rust-")
                gaps, est, rss, wall, bd = run_rust(rnd, p)
                gg[p].append(gaps)
                ee[p].append(est)
                for k, v in bd.items():
                    parts[p].setdefault(k, []).extend(v[1:] if len(v) > 1 else v)
                rss_of[p] = max(rss, rss_of.get(p, 0.0))
                wall_of[p] = wall
            loads.append(loadavg())
    if tt:
        result["torch_s"] = statistics.median(after_warmup(tt))
        result["torch_per_view_s"] = tt
    result["rounds"] = a.rounds

    def depth_errors(ours_dir: Path, theirs_dir: Path) -> dict[str, float]:
        errs = []
        for r in refs:
            cam = read_cam(a.scene / "cams" / f"{r:08d}_cam.txt")
            _, interval, _ = base_depth_range(cam, 192, a.interval_scale)
            ours = read_pfm(ours_dir / f"{r:08d}.pfm")
            theirs = read_pfm(theirs_dir / f"{r:08d}.pfm")
            if ours.shape != theirs.shape:
                raise SystemExit(
                    f"error: view {r}: depth maps are {ours.shape} and {theirs.shape}"
                )
            errs.append((np.abs(ours.astype(np.float64) - theirs) / interval).ravel())
        return percentiles(np.concatenate(errs))

    lines: list[dict[str, object]] = []
    for p in precisions if gg[first] else []:
        line = dict(result, precision=p.removesuffix("-direct"), conv=conv_of(p))
        line["rust_s"] = statistics.median(after_warmup(gg[p]))
        line["rust_estimate_s"] = statistics.median(after_warmup(ee[p]))
        line["rust_per_view_s"] = gg[p]
        line["rust_breakdown_s"] = {
            k: round(statistics.median(v), 4) for k, v in parts[p].items()
        }
        line["rust_rss_mb"] = rss_of[p]
        line["rust_wall_s"] = wall_of[p]
        out_dir = work / ("rust" if p == "fp32" else f"rust-{p}")
        if a.conv == "both" and p == "fp32":
            base = lines[0]
            line["speedup_vs_direct"] = base["rust_s"] / line["rust_s"]  # type: ignore[operator]
            line["estimate_speedup_vs_direct"] = (
                base["rust_estimate_s"] / line["rust_estimate_s"]  # type: ignore[operator]
            )
            line["rss_vs_direct"] = line["rust_rss_mb"] / base["rust_rss_mb"]  # type: ignore[operator]
            line["parity_vs_direct"] = depth_errors(out_dir, work / "rust-fp32-direct")
        if a.only is None:
            line["time_ratio"] = line["rust_s"] / result["torch_s"]  # type: ignore[operator]
            line["rss_ratio"] = line["rust_rss_mb"] / result["torch_rss_mb"]  # type: ignore[operator]
            line["parity"] = depth_errors(out_dir, work / "torch" / "depth_est")
        if p not in ("fp32", "fp32-direct"):
            base = next(
                x for x in lines if x["precision"] == "fp32" and x["conv"] == conv_of("fp32")
            )
            line["speedup_vs_fp32"] = base["rust_s"] / line["rust_s"]  # type: ignore[operator]
            line["estimate_speedup_vs_fp32"] = (
                base["rust_estimate_s"] / line["rust_estimate_s"]  # type: ignore[operator]
            )
            line["rss_vs_fp32"] = line["rust_rss_mb"] / base["rust_rss_mb"]  # type: ignore[operator]
            line["parity_vs_fp32"] = depth_errors(out_dir, work / "rust")
        lines.append(line)
    if not lines:
        lines.append(result)
    for line in lines:
        line["loadavg"] = loads
        print(json.dumps(line))
    if tmp_ctx:
        tmp_ctx.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
