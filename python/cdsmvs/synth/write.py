"""Writing a rendered scene in the MVSNet training layout (images, cams, depths, pair.txt)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from ..io import Cam, atomic_write_bytes, write_cam, write_pair, write_pfm
from .render import SceneRender

NUM_DEPTH = 192
# The marker of a scene rendered here: `cdsmvs-run` tells a user running the project's weights on
# photographs that the published ones do better, and stays quiet on a scene carrying this file.
MARKER = "synthetic.json"


def write_marker(scene_dir: Path, generator: str) -> None:
    """``scene_dir/synthetic.json``: which of our generators rendered the scene."""
    what = "a procedurally rendered scene (not photographs): cdsmvs-run does not suggest other weights for it"
    text = json.dumps({"generator": generator, "what": what}, indent=2) + "\n"
    atomic_write_bytes(scene_dir / MARKER, text.encode())


def write_scene(
    scene_dir: Path,
    render: SceneRender,
    ext: str = "jpg",
    jpeg_quality: int = 95,
    generator: str = "cdsmvs.synth",
) -> None:
    """Write a rendered scene in the MVSNet training layout under ``scene_dir``, with the marker
    naming ``generator``."""
    for sub in ("images", "cams", "depths"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    for v, (img, depth, cam, (dmin, dmax)) in enumerate(
        zip(render.images, render.depths, render.cameras, render.depth_ranges, strict=True)
    ):
        bgr = cv2.cvtColor(np.rint(img * 255.0).astype(np.uint8), cv2.COLOR_RGB2BGR)
        if ext == "jpg":
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        elif ext == "png":
            ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        else:
            raise ValueError(f"unsupported image extension {ext!r}")
        if not ok:
            raise RuntimeError(f"cannot encode image {v} of {scene_dir}")
        atomic_write_bytes(scene_dir / "images" / f"{v:08d}.{ext}", buf.tobytes())
        write_pfm(scene_dir / "depths" / f"{v:08d}.pfm", depth)
        interval = (dmax - dmin) / NUM_DEPTH
        write_cam(
            scene_dir / "cams" / f"{v:08d}_cam.txt",
            Cam(
                extrinsic=cam.extrinsic,
                intrinsic=cam.K,
                depth_min=dmin,
                depth_interval=interval,
                num_depth=NUM_DEPTH,
                depth_max=dmax,
            ),
        )
    write_pair(scene_dir / "pair.txt", render.pairs)
    write_marker(scene_dir, generator)
