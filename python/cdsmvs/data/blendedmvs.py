"""BlendedMVS (the low-resolution set)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io import Cam, read_cam, read_pfm
from .base import PathLike, SceneList, _MVSDataset, _Sample, _scene_names


class BlendedMVSDataset(_MVSDataset):
    """BlendedMVS (low-res set): ``root/PID/blended_images/%08d.jpg``, ``root/PID/cams/%08d_cam.txt``,
    ``root/PID/cams/pair.txt``, ``root/PID/rendered_depth_maps/%08d.pfm``.

    ``scenes``: PIDs or a list file (e.g. BlendedMVS' ``training_list.txt``); default all folders with
    ``cams/pair.txt``.
    """

    def __init__(
        self,
        root: PathLike,
        num_views: int = 3,
        scenes: SceneList = None,
        size: tuple[int, int] | None = None,
        crop: tuple[int, int] | None = None,
        random_crop: bool = False,
        numdepth: int = 192,
        interval_scale: float = 1.0,
        seed: int = 0,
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
        self.root = Path(root)
        names = _scene_names(scenes)
        if names is None:
            names = sorted(p.name for p in self.root.iterdir() if (p / "cams" / "pair.txt").is_file())
        self.scenes = names
        for name in names:
            pair = self.root / name / "cams" / "pair.txt"
            if not pair.is_file():
                raise FileNotFoundError(f"{pair}: scene has no cams/pair.txt")
            self._add_pairs(name, pair)

    def _image_path(self, s: _Sample, view: int) -> Path:
        return self.root / s.scene / "blended_images" / f"{view:08d}.jpg"

    def _cam(self, s: _Sample, view: int, image_size: tuple[int, int]) -> Cam:
        return read_cam(self.root / s.scene / "cams" / f"{view:08d}_cam.txt")

    def _depth(self, s: _Sample, image_size: tuple[int, int]) -> np.ndarray:
        return read_pfm(self.root / s.scene / "rendered_depth_maps" / f"{s.ref:08d}.pfm")
