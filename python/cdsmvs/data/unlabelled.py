"""Calibrated real scenes without depth, for self-supervised fine-tuning."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..io import Cam, read_cam
from .base import PathLike, _find_image, _MVSDataset, _Sample


class UnlabelledSceneDataset(_MVSDataset):
    """One calibrated scene in the MVSNet test layout, without ground truth: ``root/images/%08d.jpg|png``,
    ``root/cams/%08d_cam.txt``, ``root/pair.txt`` (e.g. ``../shared/data/dtu_scan24``).

    Samples are as for the other loaders with ``depth_gt`` all zero (unknown) and ``labelled`` False:
    the supervised losses see no pixel, the photometric ones (:mod:`cdsmvs.photometric`) train on them.
    ``sizes``: as for :class:`SevenScenesDataset`, a list of ``(W, H)`` to draw each sample's size from.
    """

    def __init__(
        self,
        root: PathLike,
        num_views: int = 3,
        size: tuple[int, int] | None = None,
        crop: tuple[int, int] | None = None,
        random_crop: bool = False,
        numdepth: int = 192,
        interval_scale: float = 1.0,
        seed: int = 0,
        random_sources: bool = False,
        source_pool: int = 5,
        use_depth_max_field: bool = False,
        sizes: Sequence[tuple[int, int]] | None = None,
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
        self.root = Path(root)
        pair = self.root / "pair.txt"
        if not pair.is_file():
            raise FileNotFoundError(f"{pair}: not an MVSNet scene folder (no pair.txt)")
        if not (self.root / "cams").is_dir():
            raise FileNotFoundError(f"{self.root / 'cams'}: the scene has no cams/ folder")
        self.scene = self.root.name
        self.sizes = [(int(w), int(h)) for w, h in sizes] if sizes else None
        self._add_pairs(self.scene, pair)

    def __getitem__(self, index: int) -> dict[str, object]:
        sample = super().__getitem__(index)
        sample["labelled"] = False
        return sample

    def _image_path(self, s: _Sample, view: int) -> Path:
        return _find_image(self.root / "images" / f"{view:08d}")

    def _cam(self, s: _Sample, view: int, image_size: tuple[int, int]) -> Cam:
        return read_cam(self.root / "cams" / f"{view:08d}_cam.txt")

    def _depth(self, s: _Sample, image_size: tuple[int, int]) -> np.ndarray:
        w, h = image_size
        return np.zeros((h, w), dtype=np.float32)
