"""Microsoft 7-Scenes: Kinect RGB-D video in the MVSNet layout; its split, colour camera, depth cleaning."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ..io import Cam, base_depth_range, read_cam, read_pair
from .base import PathLike, _find_image, _MVSDataset, _Sample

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
