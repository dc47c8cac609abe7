"""Scenes in the generic MVSNet training layout (what ``cdsmvs.synth`` and ``cdsmvs.synth_photo`` write)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io import Cam, read_cam, read_pfm
from .base import PathLike, SceneList, _find_image, _MVSDataset, _Sample, _scene_names


class MVSNetTrainDataset(_MVSDataset):
    """Scenes in the MVSNet training layout (what ``python -m cdsmvs.synth`` writes).

    ``root/SCENE/images/%08d.jpg|png``, ``root/SCENE/cams/%08d_cam.txt``, ``root/SCENE/depths/%08d.pfm``,
    ``root/SCENE/pair.txt``. ``scenes``: names, or a list file; default all folders of ``root`` with a
    ``pair.txt``. ``size = (W, H)`` resizes, ``crop = (W, H)`` crops after resizing (centred, or random with
    ``random_crop``). Reference views with fewer than ``num_views - 1`` sources are skipped.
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
        scenes: SceneList = None,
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
            names = sorted(p.name for p in self.root.iterdir() if (p / "pair.txt").is_file())
        self.scenes = names
        for name in names:
            pair = self.root / name / "pair.txt"
            if not pair.is_file():
                raise FileNotFoundError(f"{pair}: scene has no pair.txt")
            self._add_pairs(name, pair)

    def _image_path(self, s: _Sample, view: int) -> Path:
        return _find_image(self.root / s.scene / "images" / f"{view:08d}")

    def _cam(self, s: _Sample, view: int, image_size: tuple[int, int]) -> Cam:
        return read_cam(self.root / s.scene / "cams" / f"{view:08d}_cam.txt")

    def _depth(self, s: _Sample, image_size: tuple[int, int]) -> np.ndarray:
        return read_pfm(self.root / s.scene / "depths" / f"{s.ref:08d}.pfm")
