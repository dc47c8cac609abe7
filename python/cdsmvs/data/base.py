"""What every loader shares: the sample list, resizing, cropping, source draws and tensor packing."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from ..io import Cam, base_depth_range, depth_hypotheses, load_image, read_pair
from .views import crop_view, resize_depth_nearest, resize_view

PathLike = str | os.PathLike[str]
SceneList = Sequence[str | int] | PathLike | None


@dataclass(frozen=True)
class _Sample:
    scene: str
    ref: int
    srcs: tuple[int, ...]  # all listed sources, best first
    light: int = -1  # DTU lighting index


def _scene_names(scenes: SceneList) -> list[str] | None:
    """Scene names from a list, or a list file (one per line; blank lines and # comments skipped)."""
    if scenes is None:
        return None
    if isinstance(scenes, str | os.PathLike):
        path = Path(scenes)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: scene list file not found")
        names = []
        for line in path.read_text().splitlines():
            line = line.split("#", 1)[0].strip()
            if line:
                names.append(line)
        return names
    return [str(s) for s in scenes]


class _MVSDataset(Dataset[dict[str, object]]):
    """Common loading, resizing, cropping and tensor packing; subclasses say where files are."""

    def __init__(
        self,
        num_views: int,
        size: tuple[int, int] | None,
        crop: tuple[int, int] | None,
        random_crop: bool,
        numdepth: int,
        interval_scale: float,
        seed: int,
        random_sources: bool,
        use_depth_max_field: bool,
        source_pool: int = 5,
    ) -> None:
        if num_views < 1:
            raise ValueError(f"num_views must be >= 1, got {num_views}")
        self.num_views = num_views
        self.size = size
        self.crop = crop
        self.random_crop = random_crop
        self.numdepth = numdepth
        self.interval_scale = interval_scale
        self.seed = seed
        self.random_sources = random_sources
        self.source_pool = source_pool
        self.use_depth_max_field = use_depth_max_field
        self.epoch = 0
        self.samples: list[_Sample] = []
        self.skipped = 0  # reference views without enough sources
        self.sizes: list[tuple[int, int]] | None = None  # several: each sample draws its ``size``

    # --- subclass hooks ---------------------------------------------------------------------------------

    def _image_path(self, s: _Sample, view: int) -> Path:
        raise NotImplementedError

    def _cam(self, s: _Sample, view: int, image_size: tuple[int, int]) -> Cam:
        """Camera of ``view`` with K for the image as stored (``image_size = (w, h)``)."""
        raise NotImplementedError

    def _depth(self, s: _Sample, image_size: tuple[int, int]) -> np.ndarray:
        """Ground-truth depth of the reference view at the stored image size ``(w, h)``."""
        raise NotImplementedError

    # --- public -----------------------------------------------------------------------------------------

    def set_epoch(self, epoch: int) -> None:
        """Change the random crops / source draws (they depend on ``(seed, epoch, index)``)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.samples)

    def _add_pairs(self, scene: str, pair_path: Path, light: int = -1) -> None:
        for ref, srcs in read_pair(pair_path):
            ids = tuple(sid for sid, _ in srcs)
            if len(ids) < self.num_views - 1:
                self.skipped += 1
                continue
            self.samples.append(_Sample(scene=scene, ref=ref, srcs=ids, light=light))

    def __getitem__(self, index: int) -> dict[str, object]:
        if self.sizes:
            pick = np.random.default_rng([self.seed, self.epoch, index, 7]).integers(0, len(self.sizes))
            self.size = self.sizes[int(pick)]
        s = self.samples[index]
        rng = np.random.default_rng([self.seed, self.epoch, index])
        if self.random_sources:
            pool = max(min(len(s.srcs), self.source_pool), self.num_views - 1)
            pick = rng.choice(pool, self.num_views - 1, replace=False)
            srcs = [s.srcs[int(k)] for k in pick]
        else:
            srcs = list(s.srcs[: self.num_views - 1])
        views = [s.ref, *srcs]

        imgs: list[np.ndarray] = []
        ks: list[np.ndarray] = []
        es: list[np.ndarray] = []
        ref_cam: Cam | None = None
        depth: np.ndarray | None = None
        offset: tuple[int, int] | None = None
        for i, v in enumerate(views):
            img = load_image(self._image_path(s, v))
            h0, w0 = img.shape[:2]
            cam = self._cam(s, v, (w0, h0))
            k = cam.intrinsic
            if i == 0:
                ref_cam = cam
                depth = self._depth(s, (w0, h0)).astype(np.float32)
                if depth.shape != (h0, w0):
                    depth = resize_depth_nearest(depth, w0, h0)
            if self.size is not None:
                w, h = self.size
                img, k = resize_view(img, k, w, h)
                if i == 0 and depth is not None:
                    depth = resize_depth_nearest(depth, w, h)
            if self.crop is not None:
                cw, ch = self.crop
                ih, iw = img.shape[:2]
                if cw > iw or ch > ih:
                    raise ValueError(
                        f"crop {cw}x{ch} larger than the image {iw}x{ih} ({self._image_path(s, v)})"
                    )
                if offset is None:
                    if self.random_crop:
                        offset = (int(rng.integers(0, iw - cw + 1)), int(rng.integers(0, ih - ch + 1)))
                    else:
                        offset = ((iw - cw) // 2, (ih - ch) // 2)
                img, k = crop_view(img, k, offset[0], offset[1], cw, ch)
                if i == 0 and depth is not None:
                    depth = np.ascontiguousarray(
                        depth[offset[1] : offset[1] + ch, offset[0] : offset[0] + cw]
                    )
            imgs.append(img)
            ks.append(k)
            es.append(cam.extrinsic)
        assert ref_cam is not None and depth is not None
        shapes = {im.shape for im in imgs}
        if len(shapes) != 1:
            raise ValueError(
                f"{s.scene}: views {views} have different image sizes {sorted(shapes)}; pass size="
            )
        dmin, interval, dmax = base_depth_range(
            ref_cam, self.numdepth, self.interval_scale, use_depth_max_field=self.use_depth_max_field
        )
        depth_gt = torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32))
        return {
            "imgs": torch.from_numpy(np.ascontiguousarray(np.stack(imgs).transpose(0, 3, 1, 2))),
            "intrinsics": torch.from_numpy(np.stack(ks).astype(np.float32)),
            "extrinsics": torch.from_numpy(np.stack(es).astype(np.float32)),
            "depth_values": torch.from_numpy(depth_hypotheses(dmin, interval, self.numdepth)),
            "depth_interval": float(interval),
            "depth_min": float(dmin),
            "depth_max": float(dmax),
            "depth_gt": depth_gt,
            "mask": depth_gt > 0,
            "view_ids": torch.tensor(views, dtype=torch.int64),
            "scene": s.scene,
        }


def _find_image(stem: Path) -> Path:
    for ext in (".jpg", ".png", ".jpeg", ".JPG", ".PNG"):
        p = stem.with_name(stem.name + ext)
        if p.is_file():
            return p
    raise FileNotFoundError(f"{stem}.jpg/.png: image not found")
