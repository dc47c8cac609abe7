"""Training data sets in the MVSNet layouts: synthetic scenes (``cdsmvs.synth``), DTU training, BlendedMVS,
and the real RGB-D frames of Microsoft 7-Scenes (``../shared/data/seven_scenes``).

Every loader returns, per sample (a reference view and its best ``num_views - 1`` source views):

* ``imgs`` ``[V, 3, H, W]`` float32 RGB in [0, 1] (``value / 255``), view 0 the reference;
* ``intrinsics`` ``[V, 3, 3]`` and ``extrinsics`` ``[V, 4, 4]`` (world-to-camera), float32, for the
  returned image size;
* ``depth_values`` ``[numdepth]`` float32 base hypotheses ``depth_min + k * depth_interval``;
* ``depth_interval``, ``depth_min``, ``depth_max`` (floats; ``depth_max`` is the last hypothesis);
* ``depth_gt`` ``[H, W]`` float32 ground-truth depth of the reference view at the image size and ``mask``
  ``[H, W]`` bool (``depth_gt > 0``);
* ``view_ids`` ``[V]`` int64 and ``scene`` (str).

Geometry follows the spec: resizing an image to ``W x H`` scales row 0 of K by ``W / w0`` and row 1 by
``H / h0``; depth maps are resized by nearest neighbour consistently with that (target pixel ``j`` takes
source pixel ``round(j * w0 / W)``). Cropping at ``(x0, y0)`` subtracts the offset from the principal point.
Random crops are drawn from ``(seed, epoch, index)`` (see :meth:`set_epoch`), so they are reproducible.

Common options of all loaders: ``num_views`` (reference + sources; references with fewer listed sources
are skipped and counted in ``skipped``), ``size = (W, H)`` (resize), ``crop = (W, H)`` (after resizing;
centred, or random with ``random_crop``), ``numdepth``, ``interval_scale``, ``seed``,
``random_sources`` (draw the sources at random from the best ``source_pool`` listed, instead of taking
the best ``num_views - 1``) and ``use_depth_max_field`` (see :func:`cdsmvs.io.base_depth_range`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from .io import (
    Cam,
    base_depth_range,
    depth_hypotheses,
    load_image,
    read_cam,
    read_pair,
    read_pfm,
    resize_image,
)

PathLike = str | os.PathLike[str]
SceneList = Sequence[str | int] | PathLike | None

__all__ = [
    "BlendedMVSDataset",
    "DTUTrainDataset",
    "MVSNetTrainDataset",
    "SEVEN_SCENES_TRAIN",
    "SEVEN_SCENES_VAL",
    "SevenScenesDataset",
    "register_depth_to_colour",
    "seven_scenes_colour_cam",
    "seven_scenes_depth",
    "crop_view",
    "resize_depth_nearest",
    "resize_view",
]


# ----------------------------------------------------------------------------------------------------------
# Geometry-consistent image / depth transforms
# ----------------------------------------------------------------------------------------------------------


def _nearest_index(n_out: int, n_in: int) -> np.ndarray:
    """Source index per target index for a K-scaled nearest resize: ``round(j * n_in / n_out)``."""
    idx = np.floor(np.arange(n_out, dtype=np.float64) * (n_in / n_out) + 0.5).astype(np.int64)
    return np.clip(idx, 0, n_in - 1)


def resize_depth_nearest(depth: np.ndarray, w: int, h: int) -> np.ndarray:
    """Nearest-neighbour resize of a depth map consistent with scaling K by ``w / w0``, ``h / h0``."""
    h0, w0 = depth.shape[:2]
    if (h0, w0) == (h, w):
        return depth
    return np.ascontiguousarray(depth[np.ix_(_nearest_index(h, h0), _nearest_index(w, w0))])


def resize_view(img: np.ndarray, intrinsic: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear image resize to ``w x h`` with K rows 0/1 scaled by ``w / w0`` and ``h / h0``."""
    h0, w0 = img.shape[:2]
    k = np.array(intrinsic, dtype=np.float64, copy=True)
    if (h0, w0) == (h, w):
        return img, k
    k[0, :] *= w / w0
    k[1, :] *= h / h0
    return resize_image(img, w, h), k


def crop_view(
    img: np.ndarray, intrinsic: np.ndarray, x0: int, y0: int, w: int, h: int
) -> tuple[np.ndarray, np.ndarray]:
    """Crop ``img[y0:y0+h, x0:x0+w]`` and move the principal point accordingly."""
    k = np.array(intrinsic, dtype=np.float64, copy=True)
    k[0, 2] -= x0
    k[1, 2] -= y0
    return np.ascontiguousarray(img[y0 : y0 + h, x0 : x0 + w]), k


# ----------------------------------------------------------------------------------------------------------
# Shared machinery
# ----------------------------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------------------------
# Synthetic / generic MVSNet training layout
# ----------------------------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------------------------
# DTU (MVSNet's preprocessed training set)
# ----------------------------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------------------------
# BlendedMVS
# ----------------------------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------------------------
# Microsoft 7-Scenes (real Kinect RGB-D video in the MVSNet layout)
# ----------------------------------------------------------------------------------------------------------

# The split of ../shared/data/seven_scenes (500 frames of one handheld video): validation is the last
# contiguous block, where the camera turns to face a part of the room the rest of the video sees little of;
# frames 390-399 are a gap that neither side uses, and sources never cross from one block into the other.
SEVEN_SCENES_TRAIN = range(0, 390)
SEVEN_SCENES_VAL = range(400, 500)

# The colour camera. The cam files (and the depth PNGs) are those of the Kinect's depth camera: K with
# f = 585 px, the poses KinectFusion's. The colour images come from the Kinect's other camera, which has a
# wider field of view and sits beside it: aligning the depth edges with the colour edges over the video
# gives f = 525-530 px (the value commonly used for 7-Scenes colour frames is 525) and a 2-2.5 cm baseline
# along x; with f = 585 the published weights underestimate depth by ~8 % and their abs_rel doubles.
# So the loader gives the colour images K_colour and the colour camera's pose (the depth camera's,
# shifted by the baseline), and resamples the depth map into the colour image.
SEVEN_SCENES_COLOUR_F = 525.0
SEVEN_SCENES_COLOUR_BASELINE = (-0.02, 0.0, 0.0)  # colour-camera coords = depth-camera coords + this (m)

# Depth cleaning (in the colour image, 640x480): a pixel is unreliable when it is a hole (0, or outside
# the depth camera's narrower view), within ``hole_margin`` pixels of one, or within ``edge_margin``
# pixels of a depth discontinuity (a jump of more than ``edge_jump`` relative depth to a 4-neighbour):
# the registration is good to a few pixels, so depth next to an occluding contour may belong to the
# other surface.
SEVEN_SCENES_HOLE_MARGIN = 2
SEVEN_SCENES_EDGE_MARGIN = 4
SEVEN_SCENES_EDGE_JUMP = 0.03


def seven_scenes_colour_cam(cam: Cam) -> Cam:
    """The colour camera of a 7-Scenes cam file (which describes the depth camera)."""
    k = np.array(cam.intrinsic, dtype=np.float64, copy=True)
    k[0, 0] = k[1, 1] = SEVEN_SCENES_COLOUR_F
    e = np.array(cam.extrinsic, dtype=np.float64, copy=True)
    e[:3, 3] += np.asarray(SEVEN_SCENES_COLOUR_BASELINE, dtype=np.float64)
    return Cam(e, k, cam.depth_min, cam.depth_interval, cam.num_depth, cam.depth_max)


def register_depth_to_colour(depth: np.ndarray, depth_k: np.ndarray, colour_k: np.ndarray) -> np.ndarray:
    """Resample a depth-camera depth map (metres, 0 = unknown) into the colour camera's image.

    For each colour pixel the depth pixel seen along its ray is found by fixed-point iteration on the
    depth (the baseline makes the correspondence depth dependent; the first guess is the median depth),
    sampled by nearest neighbour; pixels outside the depth camera's view get 0.
    """
    h, w = depth.shape
    b = np.asarray(SEVEN_SCENES_COLOUR_BASELINE, dtype=np.float64)
    fd, fdy, cxd, cyd = depth_k[0, 0], depth_k[1, 1], depth_k[0, 2], depth_k[1, 2]
    fc, fcy, cxc, cyc = colour_k[0, 0], colour_k[1, 1], colour_k[0, 2], colour_k[1, 2]
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    xn = (uu - cxc) / fc  # colour ray: X_c / Z, Y_c / Z
    yn = (vv - cyc) / fcy
    known = depth[depth > 0]
    z = np.full_like(xn, float(np.median(known)) if known.size else 1.0)  # first guess: the median
    out = np.zeros((h, w), dtype=np.float32)
    for _ in range(3):
        ud = cxd + fd * (xn - b[0] / z)
        vd = cyd + fdy * (yn - b[1] / z)
        out = cv2.remap(
            depth.astype(np.float32),
            ud.astype(np.float32),
            vd.astype(np.float32),
            cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        z = np.where(out > 0, out.astype(np.float64), z)
    return out


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def seven_scenes_depth(
    path: PathLike,
    cam: Cam | None = None,
    hole_margin: int = SEVEN_SCENES_HOLE_MARGIN,
    edge_margin: int = SEVEN_SCENES_EDGE_MARGIN,
    edge_jump: float = SEVEN_SCENES_EDGE_JUMP,
    register: bool = True,
) -> np.ndarray:
    """A 7-Scenes depth PNG (16-bit millimetres, 0 = unknown) in metres, unreliable pixels set to 0.

    With ``register`` (and ``cam``, the frame's cam file) the depth is first resampled into the colour
    image (:func:`register_depth_to_colour`, K of the colour camera: :func:`seven_scenes_colour_cam`).
    Masked: holes and ``hole_margin`` pixels around them, ``edge_margin`` pixels around depth
    discontinuities (relative jump to a 4-neighbour above ``edge_jump``), and, with ``cam``, depth outside
    the range of the camera file's base hypotheses (:func:`cdsmvs.io.base_depth_range`).
    """
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise FileNotFoundError(f"{path}: depth image not found or unreadable")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"{path}: expected a 16-bit single-channel PNG, got {raw.dtype} {raw.shape}")
    depth = raw.astype(np.float32) / 1000.0
    if register:
        if cam is None:
            raise ValueError("register=True needs the frame's cam (the depth camera's K)")
        depth = register_depth_to_colour(depth, cam.intrinsic, seven_scenes_colour_cam(cam).intrinsic)
        raw = np.rint(depth * 1000.0).astype(np.uint16)
    valid = raw > 0
    if hole_margin > 0:
        valid &= cv2.erode(valid.astype(np.uint8), _disk(hole_margin), borderValue=1).astype(bool)
    if edge_margin > 0 and edge_jump > 0:
        d = np.where(raw > 0, depth, np.nan)
        jump = np.zeros(depth.shape, dtype=bool)
        with np.errstate(invalid="ignore"):
            dy = np.abs(d[1:, :] - d[:-1, :]) > edge_jump * np.fmin(d[1:, :], d[:-1, :])
            dx = np.abs(d[:, 1:] - d[:, :-1]) > edge_jump * np.fmin(d[:, 1:], d[:, :-1])
        jump[1:, :] |= dy
        jump[:-1, :] |= dy
        jump[:, 1:] |= dx
        jump[:, :-1] |= dx
        near_edge = cv2.dilate(jump.astype(np.uint8), _disk(edge_margin)).astype(bool)
        valid &= ~near_edge
    if cam is not None and cam.depth_min is not None:
        lo, _, hi = base_depth_range(cam)
        valid &= (depth >= lo) & (depth <= hi)
    return np.where(valid, depth, 0.0).astype(np.float32)


class SevenScenesDataset(_MVSDataset):
    """A 7-Scenes sequence in the MVSNet layout: ``root/images/%08d.jpg``, ``root/cams/%08d_cam.txt``,
    ``root/depths/%08d.png`` (16-bit millimetres, 0 = unknown), ``root/pair.txt``.

    ``frames``: the frames used, as reference views and as sources (default :data:`SEVEN_SCENES_TRAIN`;
    :data:`SEVEN_SCENES_VAL` for validation); listed sources outside it are dropped, so a training sample
    never sees a validation frame. ``sizes``: instead of one ``size``, a list to draw each sample's size
    from (reproducibly, by ``(seed, epoch, index)``), to train at several scales.
    The images get the colour camera (:func:`seven_scenes_colour_cam`: the
    cam files describe the depth camera), the depth is registered to them and cleaned
    (:func:`seven_scenes_depth`), in metres (the cams' units). Default ``size`` 320x240 (half resolution).
    """

    def __init__(
        self,
        root: PathLike,
        num_views: int = 3,
        frames: Sequence[int] | None = None,
        size: tuple[int, int] | None = (320, 240),
        crop: tuple[int, int] | None = None,
        random_crop: bool = False,
        numdepth: int = 192,
        interval_scale: float = 1.0,
        seed: int = 0,
        random_sources: bool = False,
        source_pool: int = 5,
        use_depth_max_field: bool = False,
        hole_margin: int = SEVEN_SCENES_HOLE_MARGIN,
        edge_margin: int = SEVEN_SCENES_EDGE_MARGIN,
        edge_jump: float = SEVEN_SCENES_EDGE_JUMP,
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
            raise FileNotFoundError(f"{pair}: not a 7-Scenes MVSNet folder (no pair.txt)")
        self.frames = frozenset(int(f) for f in (SEVEN_SCENES_TRAIN if frames is None else frames))
        self.hole_margin = hole_margin
        self.edge_margin = edge_margin
        self.edge_jump = edge_jump
        self.scene = self.root.name
        self.sizes = [tuple(sz) for sz in sizes] if sizes else None
        for ref, srcs in read_pair(pair):
            if ref not in self.frames:
                continue
            ids = tuple(sid for sid, _ in srcs if sid in self.frames)
            if len(ids) < self.num_views - 1:
                self.skipped += 1
                continue
            self.samples.append(_Sample(scene=self.scene, ref=ref, srcs=ids))

    def _image_path(self, s: _Sample, view: int) -> Path:
        return _find_image(self.root / "images" / f"{view:08d}")

    def _cam(self, s: _Sample, view: int, image_size: tuple[int, int]) -> Cam:
        return seven_scenes_colour_cam(read_cam(self.root / "cams" / f"{view:08d}_cam.txt"))

    def _depth(self, s: _Sample, image_size: tuple[int, int]) -> np.ndarray:
        cam = read_cam(self.root / "cams" / f"{s.ref:08d}_cam.txt")
        return seven_scenes_depth(
            self.root / "depths" / f"{s.ref:08d}.png",
            cam,
            hole_margin=self.hole_margin,
            edge_margin=self.edge_margin,
            edge_jump=self.edge_jump,
        )


# ----------------------------------------------------------------------------------------------------------
# Calibrated real scenes without depth (self-supervised fine-tuning)
# ----------------------------------------------------------------------------------------------------------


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
