"""DTU: MVSNet's preprocessed training set."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..io import Cam, read_cam, read_pfm
from .base import PathLike, SceneList, _MVSDataset, _Sample, _scene_names


def _auto_intrinsic_scale(k: np.ndarray, image_w: int) -> float:
    """Power of two that brings K's principal point to the middle of an image ``image_w`` wide."""
    cx = float(k[0, 2])
    if cx <= 0:
        return 1.0
    ratio = image_w / (2.0 * cx)
    return float(2.0 ** round(math.log2(ratio)))


class DTUTrainDataset(_MVSDataset):
    """MVSNet's DTU training set.

    Layout: ``root/Rectified/scanN_train/rect_%03d_%d_r5000.png`` (view id + 1, lighting index 0-6),
    ``root/Cameras/train/%08d_cam.txt`` (falls back to ``root/Cameras/``), ``root/Cameras/pair.txt``,
    ``root/Depths/scanN_train/depth_map_%04d.pfm``; optionally ``root/Depths_raw/scanN/depth_map_%04d.pfm``
    (full 1600x1200 depth: halved by nearest neighbour, then centre-cropped to the image size).

    * ``scans``: scan numbers or names (``scan1`` / ``scan1_train``) or a list file; default all found.
    * ``lights``: lighting indices to use (each one a separate sample); default ``0..6``.
    * ``intrinsic_scale``: factor for rows 0-1 of the files' K (MVSNet's training cams are for the 160x128
      depth maps, so 4 for the 640x512 images); ``None`` infers the power of two from the principal point.
    * ``depth_source``: ``"train"`` (``Depths``), ``"raw"`` (``Depths_raw``) or ``"auto"`` (raw when present).
    """

    def __init__(
        self,
        root: PathLike,
        num_views: int = 3,
        scans: SceneList = None,
        lights: Sequence[int] | None = None,
        size: tuple[int, int] | None = None,
        crop: tuple[int, int] | None = None,
        random_crop: bool = False,
        numdepth: int = 192,
        interval_scale: float = 1.06,
        seed: int = 0,
        intrinsic_scale: float | None = None,
        depth_source: str = "auto",
        random_sources: bool = False,
        source_pool: int = 5,
        use_depth_max_field: bool = False,
    ) -> None:
        super().__init__(
            num_views,
            size,
            crop,
            random_crop,
            numdepth,
            interval_scale,
            seed,
            random_sources,
            use_depth_max_field,
            source_pool,
        )
        if depth_source not in ("auto", "train", "raw"):
            raise ValueError(f"depth_source must be 'auto', 'train' or 'raw', got {depth_source!r}")
        self.root = Path(root)
        self.intrinsic_scale = intrinsic_scale
        self.depth_source = depth_source
        self.lights = list(range(7)) if lights is None else [int(v) for v in lights]
        cam_dir = self.root / "Cameras" / "train"
        self.cam_dir = cam_dir if cam_dir.is_dir() else self.root / "Cameras"
        names = _scene_names(scans)
        if names is None:
            rect = self.root / "Rectified"
            found = [
                p.name[: -len("_train")] for p in rect.iterdir() if p.is_dir() and p.name.endswith("_train")
            ]
            names = sorted(found, key=_scan_sort_key)
        self.scans = [_scan_name(n) for n in names]
        pair = self.root / "Cameras" / "pair.txt"
        for scan in self.scans:
            for light in self.lights:
                self._add_pairs(scan, pair, light)

    def _image_path(self, s: _Sample, view: int) -> Path:
        return self.root / "Rectified" / f"{s.scene}_train" / f"rect_{view + 1:03d}_{s.light}_r5000.png"

    def _cam(self, s: _Sample, view: int, image_size: tuple[int, int]) -> Cam:
        cam = read_cam(self.cam_dir / f"{view:08d}_cam.txt")
        scale = self.intrinsic_scale
        if scale is None:
            scale = _auto_intrinsic_scale(cam.intrinsic, image_size[0])
        if scale != 1.0:
            cam.intrinsic = cam.intrinsic.copy()
            cam.intrinsic[:2, :] *= scale
        return cam

    def _depth(self, s: _Sample, image_size: tuple[int, int]) -> np.ndarray:
        raw = self.root / "Depths_raw" / s.scene / f"depth_map_{s.ref:04d}.pfm"
        use_raw = self.depth_source == "raw" or (self.depth_source == "auto" and raw.is_file())
        if use_raw:
            d = read_pfm(raw)
            w, h = image_size
            d = d[0::2, 0::2]  # nearest halving (pixel 2j), consistent with K * 1/2
            y0 = (d.shape[0] - h) // 2
            x0 = (d.shape[1] - w) // 2
            if y0 < 0 or x0 < 0:
                raise ValueError(
                    f"{raw}: halved raw depth {d.shape[1]}x{d.shape[0]} smaller than image {w}x{h}"
                )
            return np.ascontiguousarray(d[y0 : y0 + h, x0 : x0 + w])
        return read_pfm(self.root / "Depths" / f"{s.scene}_train" / f"depth_map_{s.ref:04d}.pfm")


def _scan_name(name: str) -> str:
    n = str(name).strip()
    if n.endswith("_train"):
        n = n[: -len("_train")]
    return n if n.startswith("scan") else f"scan{int(n)}"


def _scan_sort_key(name: str) -> tuple[int, str]:
    digits = "".join(ch for ch in name if ch.isdigit())
    return (int(digits) if digits else 0, name)
