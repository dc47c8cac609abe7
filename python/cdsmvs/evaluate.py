"""Depth metrics of a model on held-out synthetic scenes, DeMoN's real two-view scenes and the 7-Scenes
validation block.

``python -m cdsmvs.evaluate --models DIR`` (ONNX graphs, run by the Rust engine; ``--engine`` or
``CDSMVS_RUN`` names the binary, default ``target/release/cdsmvs-run``) or ``--checkpoint FILE`` (PyTorch
reference), with ``--synthetic DIR``, ``--demon DIR`` and/or ``--seven-scenes DIR``.
Prints one JSON line per data set (abs_rel, delta<1.25, precision at 2/4/8 intervals) and, with
``--table``, a Markdown row per data set.

7-Scenes: every ``--seven-scenes-stride``-th frame of the validation block
(:data:`cdsmvs.data.SEVEN_SCENES_VAL`, never trained on) is a reference view, its sources taken from
``pair.txt`` but only inside the block, the colour camera's intrinsics and pose (the cam files describe
the depth camera); ground truth is the Kinect depth registered to the colour image and cleaned as for
training (:func:`cdsmvs.data.seven_scenes_depth`: holes, depth edges and out-of-range depth masked), the
depth range that of the frame's cam file.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from .io import Cam, base_depth_range, read_cam, read_pair, read_pfm, write_cam, write_pair

REPO = Path(__file__).resolve().parents[2]


def metrics(pred: np.ndarray, gt: np.ndarray, interval: float) -> dict[str, float]:
    mask = (gt > 0) & np.isfinite(pred) & (pred > 0)
    p, g = pred[mask].astype(np.float64), gt[mask].astype(np.float64)
    err = np.abs(p - g)
    ratio = np.maximum(p / g, g / p)
    return {
        "pixels": float(mask.sum()),
        "abs_rel": float((err / g).sum()),
        "delta_1.25": float((ratio < 1.25).sum()),
        "prec_2": float((err < 2 * interval).sum()),
        "prec_4": float((err < 4 * interval).sum()),
        "prec_8": float((err < 8 * interval).sum()),
    }


def summarise(parts: list[dict[str, float]]) -> dict[str, float]:
    n = sum(p["pixels"] for p in parts)
    out = {"depth_maps": float(len(parts)), "pixels": n}
    for k in ("abs_rel", "delta_1.25", "prec_2", "prec_4", "prec_8"):
        out[k] = sum(p[k] for p in parts) / max(n, 1.0)
    return out


def resize_nearest(depth: np.ndarray, h: int, w: int) -> np.ndarray:
    ys = np.minimum((np.arange(h) * depth.shape[0] / h).astype(int), depth.shape[0] - 1)
    xs = np.minimum((np.arange(w) * depth.shape[1] / w).astype(int), depth.shape[1] - 1)
    return depth[ys][:, xs]


def demon_to_mvsnet(demon: Path, out: Path, margin: float = 0.1) -> list[tuple[int, Path, float]]:
    """One MVSNet scene holding every DeMoN pair (views 2k, 2k+1); returns (ref id, gt .npy, interval)."""
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "cams").mkdir(parents=True, exist_ok=True)
    pairs: list[tuple[int, list[tuple[int, float]]]] = []
    refs: list[tuple[int, Path, float]] = []
    for k, scene in enumerate(sorted(p for p in demon.iterdir() if (p / "cam.txt").is_file())):
        kmat = np.loadtxt(scene / "cam.txt").reshape(3, 3)
        poses = np.loadtxt(scene / "poses.txt").reshape(-1, 3, 4)
        gt = np.load(scene / "0000.npy")
        valid = gt[gt > 0]
        lo, hi = np.percentile(valid, 1), np.percentile(valid, 99)
        dmin, dmax = lo * (1 - margin), hi * (1 + margin)
        for j in range(2):
            vid = 2 * k + j
            shutil.copy(scene / f"{j:04d}.jpg", out / "images" / f"{vid:08d}.jpg")
            ext = np.eye(4)
            ext[:3, :4] = poses[j]
            cam = Cam(ext, kmat, dmin, (dmax - dmin) / 192, 192, dmax)
            write_cam(out / "cams" / f"{vid:08d}_cam.txt", cam)
        pairs += [(2 * k, [(2 * k + 1, 1.0)]), (2 * k + 1, [(2 * k, 1.0)])]
        refs.append((2 * k, scene / "0000.npy", (dmax - dmin) / 192))
    write_pair(out / "pair.txt", pairs)
    return refs


def engine_path(explicit: str | None = None) -> Path:
    """The ``cdsmvs-run`` binary: ``explicit``, else ``$CDSMVS_RUN``, else this checkout's release build."""
    if explicit:
        return Path(explicit)
    env = os.environ.get("CDSMVS_RUN")
    return Path(env) if env else REPO / "target" / "release" / "cdsmvs-run"


def run_depths(
    scene: Path,
    refs: list[int],
    out: Path,
    models: str | None,
    checkpoint: str | None,
    size: str,
    views: int,
    engine: str | None = None,
    threads: int = 0,
    precision: str = "fp32",
) -> dict[int, np.ndarray]:
    """Depth maps of the reference views, by the Rust engine (``models``) or the PyTorch reference."""
    ref_list = ",".join(str(r) for r in refs)
    out.mkdir(parents=True, exist_ok=True)
    if models is not None:
        exe = engine_path(engine)
        if not exe.is_file():
            raise SystemExit(f"{exe} not found: build it with `cargo build --release` (or pass --engine)")
        cmd = [
            str(exe),
            str(scene),
            "--models",
            models,
            "--size",
            size,
            "--views",
            str(views),
            "--refs",
            ref_list,
            "--depth-dir",
            str(out),
            "--out",
            str(out / "fused.ply"),
            "--num-consistent",
            "1",
            "-q",
        ]
        if threads:
            cmd += ["--threads", str(threads)]
        if precision != "fp32":
            cmd += ["--precision", precision]
        subprocess.run(cmd, check=True)
        return {r: read_pfm(out / f"{r:08d}.pfm") for r in refs}  # named by the image stem
    from .reference import main as reference_main

    args = [str(scene), "--out", str(out), "--size", size, "--views", str(views), "--refs", ref_list]
    if checkpoint:
        args += ["--checkpoint", checkpoint]
    if reference_main(args) != 0:
        raise SystemExit("reference pipeline failed")
    return {r: read_pfm(out / "depth_est" / f"{r:08d}.pfm") for r in refs}


def eval_synthetic(root: Path, args: argparse.Namespace, work: Path) -> dict[str, float]:
    parts = []
    scenes = sorted(p for p in root.iterdir() if (p / "pair.txt").is_file())
    for scene in scenes:
        refs = [r for r, _ in read_pair(scene / "pair.txt")][: args.refs_per_scene]
        out = work / scene.name
        depths = run_depths(
            scene, refs, out, args.models, args.checkpoint, args.size, args.views, args.engine, args.threads,
            args.precision,
        )  # fmt: skip
        for r in refs:
            gt = read_pfm(scene / "depths" / f"{r:08d}.pfm")
            pred = depths[r]
            gt = resize_nearest(gt, *pred.shape)
            _, interval, _ = base_depth_range(read_cam(scene / "cams" / f"{r:08d}_cam.txt"))
            parts.append(metrics(pred, gt, interval))
    return summarise(parts)


def eval_demon(root: Path, args: argparse.Namespace, work: Path) -> dict[str, float]:
    scene = work / "demon_scene"
    refs = demon_to_mvsnet(root, scene)
    depths = run_depths(
        scene,
        [r for r, _, _ in refs],
        work / "demon_out",
        args.models,
        args.checkpoint,
        args.size,
        2,
        args.engine,
        args.threads,
        args.precision,
    )
    parts = []
    for r, gt_path, interval in refs:
        pred = depths[r]
        gt = resize_nearest(np.load(gt_path), *pred.shape)
        parts.append(metrics(pred, gt, interval))
    return summarise(parts)


def seven_scenes_val_scene(root: Path, out: Path, stride: int) -> list[tuple[int, int]]:
    """An MVSNet scene of the 7-Scenes validation block, its frames renumbered from 0 (the engine's
    ``--refs`` are view indices): the images (linked), their colour cameras
    (:func:`cdsmvs.data.seven_scenes_colour_cam`) and pair.txt restricted to the block. Returns
    ``(view id, frame)`` of the reference views: every ``stride``-th frame with a source."""
    from .data import SEVEN_SCENES_VAL, seven_scenes_colour_cam

    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "cams").mkdir(parents=True, exist_ok=True)
    frames = list(SEVEN_SCENES_VAL)
    index = {f: i for i, f in enumerate(frames)}
    for i, f in enumerate(frames):
        link = out / "images" / f"{i:08d}.jpg"
        if not link.exists():
            link.symlink_to((root / "images" / f"{f:08d}.jpg").resolve())
        cam = seven_scenes_colour_cam(read_cam(root / "cams" / f"{f:08d}_cam.txt"))
        write_cam(out / "cams" / f"{i:08d}_cam.txt", cam)
    pairs = []
    for ref, srcs in read_pair(root / "pair.txt"):
        if ref in index:
            kept = [(index[s], score) for s, score in srcs if s in index]
            if kept:
                pairs.append((index[ref], kept))
    write_pair(out / "pair.txt", pairs)
    with_sources = {r for r, _ in pairs}
    return [(index[f], f) for f in frames if index[f] in with_sources][::stride]


def eval_seven_scenes(root: Path, args: argparse.Namespace, work: Path) -> dict[str, float]:
    from .data import seven_scenes_depth

    scene = work / "seven_scenes_val"
    refs = seven_scenes_val_scene(root, scene, args.seven_scenes_stride)
    depths = run_depths(
        scene,
        [v for v, _ in refs],
        work / "seven_scenes_out",
        args.models,
        args.checkpoint,
        args.seven_scenes_size,
        args.views,
        args.engine,
        args.threads,
        args.precision,
    )
    parts = []
    for v, f in refs:
        cam = read_cam(root / "cams" / f"{f:08d}_cam.txt")
        gt = seven_scenes_depth(root / "depths" / f"{f:08d}.png", cam)
        pred = depths[v]
        gt = resize_nearest(gt, *pred.shape)
        _, interval, _ = base_depth_range(cam)
        parts.append(metrics(pred, gt, interval))
    return summarise(parts)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cdsmvs.evaluate", description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--models", help="exported ONNX folder (run by the Rust engine)")
    src.add_argument("--checkpoint", help="checkpoint (run by the PyTorch reference)")
    ap.add_argument("--synthetic", type=Path, help="held-out synthetic scenes (python -m cdsmvs.synth)")
    ap.add_argument("--demon", type=Path, help="DeMoN two-view scenes (../shared/data/demon_mvs)")
    ap.add_argument(
        "--seven-scenes", type=Path, help="7-Scenes folder (../shared/data/seven_scenes): validation block"
    )
    ap.add_argument("--size", default="320x256", help="network size for the synthetic scenes")
    ap.add_argument("--demon-size", default="640x448", help="network size for DeMoN (640x480 images)")
    ap.add_argument(
        "--seven-scenes-size", default="640x448", help="network size for 7-Scenes (640x480 images)"
    )
    ap.add_argument("--seven-scenes-stride", type=int, default=5, help="every Nth validation frame")
    ap.add_argument(
        "--engine", default=None, help="cdsmvs-run binary (default $CDSMVS_RUN or target/release)"
    )
    ap.add_argument("--threads", type=int, default=0, help="engine threads (0: one per core)")
    ap.add_argument(
        "--precision", choices=["fp32", "bf16"], default="fp32", help="the engine's --precision (--models)"
    )
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--refs-per-scene", type=int, default=3)
    ap.add_argument("--label", default=None, help="name of the weights in the table")
    ap.add_argument("--table", action="store_true", help="also print Markdown table rows")
    a = ap.parse_args(argv)
    if a.synthetic is None and a.demon is None and a.seven_scenes is None:
        ap.error("give --synthetic, --demon and/or --seven-scenes")
    if a.precision != "fp32" and a.models is None:
        ap.error("--precision bf16 is the engine's: give --models (the PyTorch reference runs in fp32)")
    label = a.label or os.path.basename(os.path.normpath(a.models or a.checkpoint))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if a.synthetic is not None:
            res = eval_synthetic(a.synthetic, a, work / "synthetic")
            rows.append(("synthetic (held out)", res))
        if a.demon is not None:
            size = a.size
            a.size = a.demon_size
            res = eval_demon(a.demon, a, work / "demon")
            a.size = size
            rows.append(("DeMoN MVS (real, 2 views)", res))
        if a.seven_scenes is not None:
            res = eval_seven_scenes(a.seven_scenes, a, work / "seven_scenes")
            rows.append(("7-Scenes validation (real)", res))
    for name, res in rows:
        print(json.dumps({"weights": label, "data": name, **res}))
    if a.table:
        for name, res in rows:
            print(
                f"| {label} | {name} | {int(res['depth_maps'])} | {res['abs_rel']:.3f} "
                f"| {res['delta_1.25']:.3f} | {res['prec_2']:.3f} | {res['prec_4']:.3f} "
                f"| {res['prec_8']:.3f} |"
            )
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
