"""Procedural multi-view-stereo training scenes, ray cast with numpy, written in the MVSNet training layout.

``generate`` renders and writes scenes in parallel processes; ``main`` is ``python -m cdsmvs.synth``.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2

from .render import render_scene
from .write import write_scene


@dataclass(frozen=True)
class _Job:
    out: str
    seed: int
    index: int
    size: tuple[int, int]
    views: int
    ss: int
    ext: str


def _run_job(job: _Job) -> tuple[int, float]:
    t0 = time.perf_counter()
    render = render_scene(job.seed, job.index, job.size, job.views, job.ss)
    write_scene(Path(job.out) / f"scene_{job.index:04d}", render, ext=job.ext)
    return job.index, time.perf_counter() - t0


def _worker_init() -> None:
    cv2.setNumThreads(1)


def generate(
    out: str | os.PathLike[str],
    scenes: int,
    seed: int = 0,
    size: tuple[int, int] = (640, 512),
    views: int = 7,
    start: int = 0,
    workers: int | None = None,
    ss: int = 2,
    ext: str = "jpg",
    verbose: bool = False,
) -> list[Path]:
    """Render scenes ``start .. start+scenes-1`` into ``out``; returns their directories."""
    if views < 2:
        raise ValueError("need at least 2 views")
    out_path = Path(out)
    out_path.mkdir(parents=True, exist_ok=True)
    jobs = [_Job(str(out_path), seed, i, size, views, ss, ext) for i in range(start, start + scenes)]
    if workers is None:
        workers = min(len(jobs), os.cpu_count() or 1)
    if workers <= 1 or len(jobs) <= 1:
        threads = cv2.getNumThreads()
        _worker_init()
        try:
            _report(map(_run_job, jobs), len(jobs), verbose)
        finally:
            cv2.setNumThreads(threads)
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_worker_init) as pool:
            _report(pool.imap_unordered(_run_job, jobs), len(jobs), verbose)
    return [out_path / f"scene_{j.index:04d}" for j in jobs]


def _report(results: Iterable[tuple[int, float]], total: int, verbose: bool) -> None:
    for n, (index, secs) in enumerate(results, 1):
        if verbose:
            print(f"[{n}/{total}] scene_{index:04d} {secs:.2f}s", file=sys.stderr, flush=True)


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"size must be WxH, got {text!r}") from e
    if w < 8 or h < 8:
        raise argparse.ArgumentTypeError(f"size too small: {text!r}")
    return w, h


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cdsmvs.synth", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="output directory (scene_XXXX folders go here)")
    ap.add_argument("--scenes", type=int, default=1, help="number of scenes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start", type=int, default=0, help="index of the first scene (for sharding)")
    ap.add_argument("--size", type=_parse_size, default=None, help="WxH (default 640x512)")
    ap.add_argument("--views", type=int, default=None, help="views per scene (default 7)")
    ap.add_argument("--ss", type=int, default=2, help="supersampling per axis for colour (1: off)")
    ap.add_argument("--ext", choices=["jpg", "png"], default="jpg")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    ap.add_argument("--tiny", action="store_true", help="test scenes: 128x128, 3 views (unless given)")
    ap.add_argument("-q", "--quiet", action="store_true")
    args = ap.parse_args(argv)
    size = args.size or ((128, 128) if args.tiny else (640, 512))
    views = args.views or (3 if args.tiny else 7)
    t0 = time.perf_counter()
    generate(
        args.out,
        args.scenes,
        seed=args.seed,
        size=size,
        views=views,
        start=args.start,
        workers=args.workers,
        ss=args.ss,
        ext=args.ext,
        verbose=not args.quiet,
    )
    if not args.quiet:
        print(f"{args.scenes} scenes in {time.perf_counter() - t0:.1f}s", file=sys.stderr)
    return 0
