"""Pseudo ground truth for a calibrated scene without depth: the engine's depth maps, kept only where
enough other views agree geometrically, written as an MVSNet training scene (self-training).

``python -m cdsmvs.pseudo_labels --scene DIR --depths DIR --out DIR``: ``--scene`` in the MVSNet test
layout (``images/``, ``cams/``, ``pair.txt``, e.g. ``../shared/data/dtu_scan24``); ``--depths`` what
``cdsmvs-run SCENE --depth-dir DIR`` wrote for every view (``STEM.pfm``, all at one size). A reference
pixel is kept when, for at least ``--min-consistent`` of its ``--sources`` listed sources, its depth
projected into the source, read there and projected back lands within ``--max-pixel`` pixels and
``--max-relative`` relative depth of where it started (the usual geometric consistency test of MVS
fusion). The output scene (``OUT/SCENE/{images,cams,depths,pair.txt}``) has the images resized to the
depth maps' size, the cameras scaled with them and the kept depth as ``depths/%08d.pfm`` (0 = unknown), so
:class:`cdsmvs.data.MVSNetTrainDataset` trains on it.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .io import Cam, load_image, read_cam, read_pair, read_pfm, write_cam, write_pair, write_pfm


@dataclass(frozen=True)
class ConsistencyOptions:
    sources: int = 10
    min_consistent: int = 3
    max_pixel: float = 1.0
    max_relative: float = 0.01

    def validate(self) -> None:
        if self.sources < 1 or not 1 <= self.min_consistent <= self.sources:
            raise ValueError(f"need 1 <= min_consistent ({self.min_consistent}) <= sources ({self.sources})")
        if self.max_pixel <= 0 or self.max_relative <= 0:
            raise ValueError("max_pixel and max_relative must be > 0")


def scaled_cam(cam: Cam, sx: float, sy: float) -> Cam:
    """``cam`` for its image resized by ``(sx, sy)`` (row 0 of K times ``sx``, row 1 times ``sy``)."""
    k = cam.intrinsic.copy()
    k[0] *= sx
    k[1] *= sy
    return Cam(cam.extrinsic.copy(), k, cam.depth_min, cam.depth_interval, cam.num_depth, cam.depth_max)


def consistent_count(
    depth: np.ndarray, cam: Cam, others: list[tuple[np.ndarray, Cam]], opts: ConsistencyOptions
) -> np.ndarray:
    """Per pixel of ``depth [H,W]``, how many of ``others`` (depth map and camera, same size) agree."""
    h, w = depth.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    pix = np.stack([xs.ravel(), ys.ravel(), np.ones(h * w)])
    d = depth.astype(np.float64).ravel()
    ref_cam_pts = np.linalg.inv(cam.intrinsic) @ pix * d
    r_ref, t_ref = cam.extrinsic[:3, :3], cam.extrinsic[:3, 3:4]
    world = r_ref.T @ (ref_cam_pts - t_ref)
    count = np.zeros(h * w, dtype=np.int32)
    for depth_s, cam_s in others:
        r_s, t_s = cam_s.extrinsic[:3, :3], cam_s.extrinsic[:3, 3:4]
        p = cam_s.intrinsic @ (r_s @ world + t_s)
        z = p[2]
        front = (z > 1e-9) & (d > 0)
        zs = np.where(front, z, 1.0)
        u, v = p[0] / zs, p[1] / zs
        ui, vi = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
        inside = front & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
        ds = np.zeros(h * w)
        ds[inside] = depth_s[vi[inside], ui[inside]]
        ok = inside & (ds > 0)
        # back from the source pixel at the source's depth into the reference
        src_pix = np.stack([u, v, np.ones(h * w)])
        src_pts = np.linalg.inv(cam_s.intrinsic) @ src_pix * ds
        world_b = r_s.T @ (src_pts - t_s)
        q = cam.intrinsic @ (r_ref @ world_b + t_ref)
        zq = np.where(ok & (q[2] > 1e-9), q[2], 1.0)
        du = q[0] / zq - pix[0]
        dv = q[1] / zq - pix[1]
        rel = np.abs(zq - d) / np.maximum(d, 1e-12)
        agree = ok & (q[2] > 1e-9) & (np.hypot(du, dv) < opts.max_pixel) & (rel < opts.max_relative)
        count += agree
    return count.reshape(h, w)


def find_depth(depths: Path, stem: str) -> Path:
    p = depths / f"{stem}.pfm"
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no depth map for view {stem} (run cdsmvs-run --depth-dir first)")
    return p


def write_view(out: Path, stem: str, rgb: np.ndarray, cam: Cam) -> None:
    """A view's image (float RGB, already at the depth maps' size) as PNG and its (scaled) camera."""
    rgb8 = np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)
    cv2.imwrite(str(out / "images" / f"{stem}.png"), cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR))
    write_cam(out / "cams" / f"{stem}_cam.txt", cam)


def make_scene(scene: Path, depths: Path, out: Path, opts: ConsistencyOptions) -> dict[str, float]:
    """Write the pseudo-labelled scene; returns the share of pixels kept, overall and per view."""
    opts.validate()
    pairs = read_pair(scene / "pair.txt")
    images = {p.stem: p for p in (scene / "images").iterdir() if p.suffix.lower() in (".jpg", ".png")}
    maps: dict[int, tuple[np.ndarray, Cam]] = {}
    pictures: dict[int, np.ndarray] = {}
    for view in sorted({r for r, _ in pairs} | {s for _, srcs in pairs for s, _ in srcs}):
        stem = f"{view:08d}"
        if stem not in images:
            raise FileNotFoundError(f"{scene / 'images'}/{stem}.jpg: image of view {view} not found")
        depth = read_pfm(find_depth(depths, stem))
        cam = read_cam(scene / "cams" / f"{stem}_cam.txt")
        img = load_image(images[stem])
        (h0, w0), (h, w) = img.shape[:2], depth.shape
        # area averaging when shrinking: a photograph's look, no aliasing
        pictures[view] = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        maps[view] = (
            np.where(np.isfinite(depth), depth, 0.0).astype(np.float32),
            scaled_cam(cam, w / w0, h / h0),
        )
    shapes = {d.shape for d, _ in maps.values()}
    if len(shapes) != 1:
        raise ValueError(
            f"{depths}: the depth maps differ in size ({sorted(shapes)}); run cdsmvs-run with one --size"
        )
    for sub in ("images", "cams", "depths"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    for view, (_, cam) in maps.items():  # sources need images and cameras too
        write_view(out, f"{view:08d}", pictures[view], cam)
    kept: dict[str, float] = {}
    total_kept = total = 0
    for ref, srcs in pairs:
        depth, cam = maps[ref]
        others = [maps[s] for s, _ in srcs[: opts.sources]]
        if len(others) < opts.min_consistent:
            continue
        keep = consistent_count(depth, cam, others, opts) >= opts.min_consistent
        stem = f"{ref:08d}"
        write_pfm(out / "depths" / f"{stem}.pfm", np.where(keep, depth, 0.0).astype(np.float32))
        kept[stem] = float(keep.mean())
        total_kept += int(keep.sum())
        total += keep.size
    write_pair(out / "pair.txt", [(r, s) for r, s in pairs if f"{r:08d}" in kept])
    return {"kept": total_kept / max(total, 1), **kept}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cdsmvs.pseudo_labels", description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path, required=True, help="calibrated scene (MVSNet test layout)")
    ap.add_argument("--depths", type=Path, required=True, help="cdsmvs-run --depth-dir output for it")
    ap.add_argument("--out", type=Path, required=True, help="output scene folder")
    d = ConsistencyOptions()
    ap.add_argument("--sources", type=int, default=d.sources)
    ap.add_argument("--min-consistent", type=int, default=d.min_consistent)
    ap.add_argument("--max-pixel", type=float, default=d.max_pixel)
    ap.add_argument("--max-relative", type=float, default=d.max_relative)
    a = ap.parse_args(argv)
    opts = ConsistencyOptions(a.sources, a.min_consistent, a.max_pixel, a.max_relative)
    try:
        stats = make_scene(a.scene, a.depths, a.out, opts)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(json.dumps({"kept": round(stats["kept"], 4), "views": len(stats) - 1}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
