"""Synthetic training scenes that look like photographs: textures cut from real photographs, rooms with
planar walls and floors, streets of facades under an open sky, clutter and occluders, glossy and dark
surfaces, per-view exposure and sensor noise, and handheld camera paths (forward motion, sideways motion,
panning) besides object orbits.

The ray casting, view selection and file layout are :mod:`cdsmvs.synth`'s (the MVSNet training layout);
this module adds the scene kinds, the photographic textures and a camera model closer to a handheld
camera. Photographs are read at generation time from the folders given (e.g. ``../shared/data/dtu_scan24/
images``) and, with ``--skimage``, from the public-domain / CC0 sample images that ship inside the
scikit-image package (:data:`SKIMAGE_IMAGES`, read from the installed package folder: nothing is
downloaded). Nothing is copied into the output except the rendered views.

Scene ``k`` of seed ``s`` depends only on ``(s, k)``, the options and the photographs (sorted by path).

``python -m cdsmvs.synth_photo --out DIR --scenes N --seed S --photos DIR [--photos DIR ...] [--skimage]
[--size 320x256] [--views 7] [--kinds room,street,objects]``
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from .synth.cli import _parse_size, _report
from .synth.layout import Scene, ViewCamera, _build_scene, _look_at
from .synth.pairs import _view_pairs
from .synth.primitives import (
    Box,
    Cylinder,
    GroundPlane,
    Primitive,
    Rays,
    Sphere,
    _local_rays,
    _random_rotation,
    _rotz,
)
from .synth.render import SceneRender, _cast, _shade
from .synth.textures import F32, _blur_wrap
from .synth.write import write_scene

__all__ = [
    "KINDS",
    "SKIMAGE_IMAGES",
    "PhotoLibrary",
    "RoomShell",
    "generate",
    "main",
    "render_photo_scene",
]

KINDS = ("room", "street", "objects")
# scikit-image sample photographs without copyright restrictions (public domain or CC0, per their
# docstrings in skimage.data): the files ship inside the package.
SKIMAGE_IMAGES = (
    "astronaut.png",
    "brick.png",
    "camera.png",
    "chelsea.png",
    "coffee.png",
    "coins.png",
    "grass.png",
    "gravel.png",
    "rocket.jpg",
)
_EXTS = (".jpg", ".jpeg", ".png")
_MAX_SIDE = 800  # photographs are kept at most this large (texture crops need no more)


# ----------------------------------------------------------------------------------------------------------
# Photographs and textures
# ----------------------------------------------------------------------------------------------------------


def skimage_paths() -> list[Path]:
    """The files of :data:`SKIMAGE_IMAGES` inside the installed scikit-image (no download)."""
    try:
        import skimage.data
    except ImportError as e:
        raise RuntimeError("--skimage needs scikit-image: pip install 'scikit-image>=0.22'") from e
    root = Path(skimage.data.__file__).parent
    paths = [root / name for name in SKIMAGE_IMAGES]
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"scikit-image sample images missing: {', '.join(missing)}")
    return paths


@lru_cache(maxsize=256)
def _load_photo(path: str) -> np.ndarray:
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: cannot decode image")
    h, w = img.shape[:2]
    s = _MAX_SIDE / max(h, w)
    if s < 1.0:
        img = cv2.resize(img, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(F32) / F32(255.0)


@dataclass
class PhotoLibrary:
    """Real photographs to cut textures from (sorted paths, so generation is reproducible)."""

    paths: list[Path]

    @classmethod
    def from_sources(cls, folders: Sequence[str | os.PathLike[str]], use_skimage: bool) -> PhotoLibrary:
        paths: list[Path] = []
        for folder in folders:
            d = Path(folder)
            if not d.is_dir():
                raise FileNotFoundError(f"{d}: photo folder not found")
            found = sorted(p for p in d.iterdir() if p.suffix.lower() in _EXTS and p.is_file())
            if not found:
                raise ValueError(f"{d}: no .jpg/.png photographs in it")
            paths += found
        if use_skimage:
            paths += skimage_paths()
        if not paths:
            raise ValueError("no photographs: give --photos DIR and/or --skimage")
        return cls(paths=paths)

    def texture(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """A seamless ``size x size`` RGB texture: a random crop of a photograph, mirrored into a 2x2
        tile (no seams when wrapped), colour-jittered. Crops with almost no contrast (e.g. Middlebury's
        black backgrounds) are redrawn a few times."""
        half = size // 2
        crop = None
        for _ in range(6):
            img = _load_photo(str(self.paths[int(rng.integers(len(self.paths)))]))
            h, w = img.shape[:2]
            side = int(min(h, w) * float(rng.uniform(0.12, 0.7)))
            side = max(side, 16)
            y0 = int(rng.integers(0, h - side + 1))
            x0 = int(rng.integers(0, w - side + 1))
            crop = img[y0 : y0 + side, x0 : x0 + side]
            if float(crop.std()) > 0.04:
                break
        assert crop is not None
        a = cv2.resize(np.ascontiguousarray(crop), (half, half), interpolation=cv2.INTER_AREA)
        k = int(rng.integers(4))
        a = np.rot90(a, k)
        tile = np.concatenate(
            [np.concatenate([a, a[:, ::-1]], 1), np.concatenate([a[::-1], a[::-1, ::-1]], 1)]
        )
        gain = F32(rng.uniform(0.75, 1.2)) * (F32(1.0) + rng.uniform(-0.08, 0.08, 3).astype(F32))
        grey = tile.mean(axis=2, keepdims=True)
        sat = F32(rng.uniform(0.6, 1.3))
        tile = (grey + (tile - grey) * sat) * gain
        return np.clip(np.ascontiguousarray(tile), 0.0, 1.0).astype(F32)


def _plain(rng: np.random.Generator, lib: PhotoLibrary, size: int) -> np.ndarray:
    """A low-texture surface (painted wall, sky-lit plaster): a photo texture blurred and faded."""
    t = lib.texture(rng, size)
    t = _blur_wrap(t, size / 16)
    mean = t.reshape(-1, 3).mean(axis=0)
    return np.clip(mean + (t - mean) * F32(rng.uniform(0.2, 0.6)), 0.0, 1.0).astype(F32)


def _pick(rng: np.random.Generator, lib: PhotoLibrary, size: int, plain_prob: float) -> np.ndarray:
    return _plain(rng, lib, size) if rng.random() < plain_prob else lib.texture(rng, size)


# ----------------------------------------------------------------------------------------------------------
# The inside of a box: room walls and ceiling
# ----------------------------------------------------------------------------------------------------------


@dataclass
class RoomShell(Box):
    """The inside faces of an oriented box, seen from a camera inside it (normals point inwards)."""

    def intersect(self, o: np.ndarray, rays: Rays) -> np.ndarray:
        ol = (self.rot.T @ (o - self.centre)).astype(F32)
        dl = _local_rays(self.rot, rays)
        tmax = np.full(dl[0].shape, np.inf, dtype=F32)
        for ax in range(3):
            d = np.where(np.abs(dl[ax]) < 1e-12, F32(1e-12), dl[ax])
            inv = F32(1.0) / d
            t1 = (F32(-self.half[ax]) - ol[ax]) * inv
            t2 = (F32(self.half[ax]) - ol[ax]) * inv
            np.minimum(tmax, np.maximum(t1, t2), out=tmax)
        tmax[~(tmax > 0)] = np.inf
        return tmax

    def bound(self) -> tuple[np.ndarray, float] | None:
        return None  # the camera is inside: never clip to a screen rectangle

    def surface(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n, u, v = super().surface(p)
        return -n, u, v


# ----------------------------------------------------------------------------------------------------------
# Scenes
# ----------------------------------------------------------------------------------------------------------


@dataclass
class PhotoScene:
    scene: Scene
    gloss: dict[int, tuple[float, float]] = field(default_factory=dict)  # primitive -> (strength, power)
    exposure: list[float] = field(default_factory=list)  # per view gain
    gamma: float = 1.0
    vignette: float = 0.0
    blur: float = 0.0


def _intrinsic(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    fx = width * float(rng.uniform(0.75, 1.3))
    return np.array(
        [
            [fx, 0.0, (width - 1) / 2 + float(rng.uniform(-0.02, 0.02)) * width],
            [
                0.0,
                fx * float(rng.uniform(0.995, 1.005)),
                (height - 1) / 2 + float(rng.uniform(-0.02, 0.02)) * height,
            ],
            [0.0, 0.0, 1.0],
        ]
    )


def _direction(yaw: float, pitch: float) -> np.ndarray:
    return np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])


def handheld_path(
    rng: np.random.Generator, start: np.ndarray, yaw: float, pitch: float, n_views: int, step: float
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Camera centres and look-at targets of a handheld video: forward motion, sideways motion or a pan
    (rotation about a nearly fixed point), with hand jitter in position and angle."""
    motion = str(rng.choice(["forward", "sideways", "pan", "forward_turn"], p=[0.35, 0.3, 0.15, 0.2]))
    yaw_rate = 0.0
    if motion == "pan":
        yaw_rate = math.radians(float(rng.uniform(3, 7))) * float(rng.choice([-1, 1]))
        step *= 0.5  # a hand panning still translates: some parallax
    elif motion == "forward_turn":
        yaw_rate = math.radians(float(rng.uniform(1.5, 4))) * float(rng.choice([-1, 1]))
    fwd = _direction(yaw, 0.0)
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    heading = fwd if motion in ("forward", "forward_turn") else right * float(rng.choice([-1, 1]))
    if motion == "pan":
        heading = fwd
    out = []
    pos = start.astype(float).copy()
    for i in range(n_views):
        y = yaw + yaw_rate * i + math.radians(float(rng.normal(0, 1.5)))
        p = pitch + math.radians(float(rng.normal(0, 1.5)))
        c = pos + rng.normal(0, 0.05 * step + 0.005, 3)
        out.append((c, c + _direction(y, p)))
        h = heading if motion != "forward_turn" else _direction(yaw + yaw_rate * i, 0.0)
        pos = pos + h * step * float(rng.uniform(0.8, 1.2))
    return out


def _cams(
    rng: np.random.Generator, k: np.ndarray, path: list[tuple[np.ndarray, np.ndarray]]
) -> list[ViewCamera]:
    roll_sigma = math.radians(float(rng.uniform(0.5, 4)))
    return [ViewCamera(K=k.copy(), R=_look_at(c, t, float(rng.normal(0, roll_sigma))), C=c) for c, t in path]


def _clear_of(cams: Sequence[ViewCamera], centre: np.ndarray, radius: float, margin: float) -> bool:
    return all(float(np.linalg.norm(c.C - centre)) > radius + margin for c in cams)


def _clutter(
    rng: np.random.Generator,
    lib: PhotoLibrary,
    cams: Sequence[ViewCamera],
    n: int,
    region: tuple[float, float, float, float],
    scale: float,
    floor_z: float = 0.0,
) -> list[Primitive]:
    """Up to ``n`` boxes, spheres and cylinders standing on the floor in ``region`` (x0, x1, y0, y1),
    clear of the cameras (those close to a camera are the occluders)."""
    out: list[Primitive] = []
    x0, x1, y0, y1 = region
    for _ in range(n * 4):
        if len(out) >= n:
            break
        kind = str(rng.choice(["box", "sphere", "cylinder"], p=[0.55, 0.2, 0.25]))
        tex = _pick(rng, lib, 256, 0.15)
        dens = float(rng.uniform(150, 400)) / scale
        xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        prim: Primitive
        if kind == "box":
            half = rng.uniform([0.1, 0.1, 0.1], [0.6, 0.6, 0.8]) * scale
            centre = np.array(
                [
                    xy[0],
                    xy[1],
                    floor_z + half[2] + (float(rng.uniform(0, 0.8)) * scale if rng.random() < 0.15 else 0.0),
                ]
            )
            prim = Box(
                texture=tex,
                density=dens,
                centre=centre,
                half=half,
                rot=_rotz(float(rng.uniform(0, 2 * np.pi))),
                face_offsets=rng.uniform(0, 256, (6, 2)),
            )
            rad = float(np.linalg.norm(half))
        elif kind == "sphere":
            r = float(rng.uniform(0.1, 0.5)) * scale
            centre = np.array([xy[0], xy[1], floor_z + r])
            prim = Sphere(
                texture=tex,
                density=dens,
                centre=centre,
                radius=r,
                rot=_random_rotation(rng),
                repeats=max(1, round(2 * np.pi * r * dens / 256)),
            )
            rad = r
        else:
            r = float(rng.uniform(0.05, 0.35)) * scale
            hh = float(rng.uniform(0.2, 1.2)) * scale
            centre = np.array([xy[0], xy[1], floor_z + hh])
            prim = Cylinder(
                texture=tex,
                density=dens,
                centre=centre,
                radius=r,
                half_height=hh,
                rot=_rotz(float(rng.uniform(0, 6.3))),
                repeats=max(1, round(2 * np.pi * r * dens / 256)),
            )
            rad = math.hypot(r, hh)
        if _clear_of(cams, centre, rad, 0.25 * scale):
            out.append(prim)
    return out


def _room(
    rng: np.random.Generator, lib: PhotoLibrary, width: int, height: int, n_views: int
) -> tuple[Scene, list[int]]:
    """A room (floor, walls, ceiling) with furniture-like clutter, filmed handheld from inside."""
    sx, sy, sz = float(rng.uniform(3.0, 7.0)), float(rng.uniform(3.0, 7.0)), float(rng.uniform(2.4, 3.2))
    k = _intrinsic(rng, width, height)
    start = np.array([rng.uniform(-0.25, 0.25) * sx, rng.uniform(-0.25, 0.25) * sy, rng.uniform(1.2, 1.8)])
    yaw = float(rng.uniform(0, 2 * np.pi))
    path = handheld_path(
        rng, start, yaw, math.radians(float(rng.uniform(-30, 5))), n_views, float(rng.uniform(0.05, 0.2))
    )
    # keep the path inside the room
    lim = np.array([sx / 2 - 0.3, sy / 2 - 0.3, sz - 0.3])
    path = [
        (np.clip(c, [-lim[0], -lim[1], 0.3], lim), np.clip(c, [-lim[0], -lim[1], 0.3], lim) + (t - c))
        for c, t in path
    ]
    cams = _cams(rng, k, path)
    prims: list[Primitive] = [
        GroundPlane(
            texture=_pick(rng, lib, 512, 0.2),
            density=float(rng.uniform(80, 250)),
            offset=(float(rng.uniform(0, 512)), float(rng.uniform(0, 512))),
        ),
        RoomShell(
            texture=_pick(rng, lib, 512, 0.45),
            density=float(rng.uniform(60, 200)),
            centre=np.array([0.0, 0.0, sz / 2 - 0.02]),
            half=np.array([sx / 2, sy / 2, sz / 2 + 0.02]),
            rot=np.eye(3),
            face_offsets=rng.uniform(0, 512, (6, 2)),
        ),
    ]
    # posters and shelves on the walls
    for _ in range(int(rng.integers(1, 5))):
        wall = int(rng.integers(4))
        ax, sign = wall // 2, (1 if wall % 2 else -1)
        half = np.array([rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.8), rng.uniform(0.15, 0.6)])
        half[ax] = float(rng.uniform(0.01, 0.2))
        centre = np.array(
            [rng.uniform(-0.35, 0.35) * sx, rng.uniform(-0.35, 0.35) * sy, rng.uniform(0.8, sz - 0.6)]
        )
        centre[ax] = sign * ((sx if ax == 0 else sy) / 2 - half[ax])
        if _clear_of(cams, centre, float(np.linalg.norm(half)), 0.2):
            prims.append(
                Box(
                    texture=lib.texture(rng, 256),
                    density=float(rng.uniform(150, 400)),
                    centre=centre,
                    half=half,
                    rot=np.eye(3),
                    face_offsets=rng.uniform(0, 256, (6, 2)),
                )
            )
    prims += _clutter(
        rng,
        lib,
        cams,
        int(rng.integers(3, 9)),
        (-sx / 2 + 0.3, sx / 2 - 0.3, -sy / 2 + 0.3, sy / 2 - 0.3),
        1.0,
    )
    glossy = [i for i in range(len(prims)) if rng.random() < 0.25]
    return _lit(rng, prims, cams, indoor=True), glossy


def _street(
    rng: np.random.Generator, lib: PhotoLibrary, width: int, height: int, n_views: int
) -> tuple[Scene, list[int]]:
    """A street: ground, rows of facades (boxes) on both sides and at the end, open sky, parked boxes,
    poles and bushes; filmed walking along it or sideways past the facades."""
    w = float(rng.uniform(6, 16))  # street width
    k = _intrinsic(rng, width, height)
    start = np.array([rng.uniform(-0.25, 0.25) * w, 0.0, rng.uniform(1.3, 2.0)])
    yaw = math.pi / 2 + math.radians(float(rng.uniform(-60, 60)))
    path = handheld_path(
        rng, start, yaw, math.radians(float(rng.uniform(-12, 8))), n_views, float(rng.uniform(0.2, 0.9))
    )
    lim = w / 2 - 0.8  # stay on the street, out of the facades
    path = [
        (c, t)
        if abs(c[0]) <= lim
        else (c * [0, 1, 1] + [math.copysign(lim, c[0]), 0, 0], t + [math.copysign(lim, c[0]) - c[0], 0, 0])
        for c, t in path
    ]
    cams = _cams(rng, k, path)
    ymax = float(rng.uniform(25, 60))
    prims: list[Primitive] = [
        GroundPlane(
            texture=_pick(rng, lib, 512, 0.15),
            density=float(rng.uniform(30, 120)),
            offset=(float(rng.uniform(0, 512)), float(rng.uniform(0, 512))),
            radius=ymax + 20,
        ),
    ]
    for side in (-1, 1):
        y = float(rng.uniform(-25, -5))
        while y < ymax:
            length = float(rng.uniform(4, 14))
            depth = float(rng.uniform(4, 10))
            tall = float(rng.uniform(3, 18))
            setback = float(rng.uniform(0, 3)) if rng.random() < 0.4 else 0.0
            centre = np.array([side * (w / 2 + setback + depth / 2), y + length / 2, tall / 2])
            prims.append(
                Box(
                    texture=_pick(rng, lib, 512, 0.2),
                    density=float(rng.uniform(20, 80)),
                    centre=centre,
                    half=np.array([depth / 2, length / 2, tall / 2]),
                    rot=np.eye(3),
                    face_offsets=rng.uniform(0, 512, (6, 2)),
                )
            )
            y += length + (float(rng.uniform(1, 8)) if rng.random() < 0.35 else 0.0)
    if rng.random() < 0.7:  # buildings closing the street
        tall = float(rng.uniform(5, 25))
        prims.append(
            Box(
                texture=_pick(rng, lib, 512, 0.2),
                density=float(rng.uniform(15, 60)),
                centre=np.array([float(rng.uniform(-5, 5)), ymax + 5, tall / 2]),
                half=np.array([w / 2 + 15, 5, tall / 2]),
                rot=_rotz(math.radians(float(rng.uniform(-20, 20)))),
                face_offsets=rng.uniform(0, 512, (6, 2)),
            )
        )
    prims += _clutter(
        rng, lib, cams, int(rng.integers(4, 14)), (-w / 2 + 0.5, w / 2 - 0.5, -2.0, ymax * 0.6), 2.5
    )
    glossy = [i for i in range(1, len(prims)) if rng.random() < 0.2]
    return _lit(rng, prims, cams, indoor=False), glossy


def _objects(
    rng: np.random.Generator, lib: PhotoLibrary, width: int, height: int, n_views: int
) -> tuple[Scene, list[int]]:
    """:mod:`cdsmvs.synth`'s orbit scenes (objects on a ground disc in a dome) with photo textures."""
    scene = _build_scene(rng, width, height, n_views)
    for prim in scene.primitives:
        if rng.random() < 0.85:
            prim.texture = _pick(rng, lib, prim.texture.shape[0] if prim.texture.shape[0] >= 64 else 256, 0.1)
    glossy = [i for i in range(2, len(scene.primitives)) if rng.random() < 0.25]
    return scene, glossy


def _lit(rng: np.random.Generator, prims: list[Primitive], cams: list[ViewCamera], indoor: bool) -> Scene:
    a = float(rng.uniform(0, 2 * np.pi))
    le = math.radians(float(rng.uniform(20, 80)))
    light = np.array([math.cos(a) * math.cos(le), math.sin(a) * math.cos(le), math.sin(le)])
    ambient = float(rng.uniform(0.35, 0.6)) if indoor else float(rng.uniform(0.25, 0.5))
    sky = (
        np.array([0.75, 0.8, 0.9]) * float(rng.uniform(0.8, 1.1)),
        np.array([0.35, 0.5, 0.85]) * float(rng.uniform(0.7, 1.1)),
    )
    return Scene(
        primitives=prims,
        cameras=cams,
        light_dir=light,
        light_colour=np.clip(1.0 - rng.uniform(0, 0.2, 3), 0, 1),
        ambient=ambient,
        diffuse=1.0 - ambient * 0.5,
        sky=(np.clip(sky[0], 0, 1), np.clip(sky[1], 0, 1)),
        noise_sigma=float(rng.uniform(0.003, 0.02)),
    )


# ----------------------------------------------------------------------------------------------------------
# Rendering: synth's shading (with the specular lobe on glossy surfaces), then a camera response
# ----------------------------------------------------------------------------------------------------------


def _camera_response(ps: PhotoScene, img: np.ndarray, view: int, rng: np.random.Generator) -> np.ndarray:
    h, w = img.shape[:2]
    out = img * F32(ps.exposure[view])
    if ps.vignette > 0:
        yy, xx = np.mgrid[0:h, 0:w].astype(F32)
        r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / F32((w / 2) ** 2 + (h / 2) ** 2)
        out = out * (F32(1.0) - F32(ps.vignette) * r2)[..., None]
    if ps.blur > 0:
        out = cv2.GaussianBlur(out, (0, 0), sigmaX=ps.blur)
    out = np.clip(out, 0.0, 1.0) ** F32(ps.gamma)
    sigma = ps.scene.noise_sigma
    # shot-like noise: stronger in bright pixels, plus read noise
    noise = rng.normal(0.0, 1.0, out.shape).astype(F32) * (F32(sigma) * (F32(0.5) + np.sqrt(out)))
    return np.clip(out + noise, 0.0, 1.0).astype(F32)


def build_photo_scene(
    rng: np.random.Generator, lib: PhotoLibrary, kind: str, width: int, height: int, n_views: int
) -> PhotoScene:
    if kind == "room":
        scene, glossy = _room(rng, lib, width, height, n_views)
    elif kind == "street":
        scene, glossy = _street(rng, lib, width, height, n_views)
    elif kind == "objects":
        scene, glossy = _objects(rng, lib, width, height, n_views)
    else:
        raise ValueError(f"unknown scene kind {kind!r}: expected one of {', '.join(KINDS)}")
    gloss = {i: (float(rng.uniform(0.15, 0.6)), float(rng.uniform(8, 60))) for i in glossy}
    base = (
        float(rng.uniform(0.45, 0.7)) if rng.random() < 0.15 else float(rng.uniform(0.8, 1.25))
    )  # dark scenes
    if base < 0.75:
        scene.noise_sigma *= 2.0
    exposure = [base * float(rng.uniform(0.9, 1.1)) for _ in range(n_views)]
    return PhotoScene(
        scene=scene,
        gloss=gloss,
        exposure=exposure,
        gamma=float(rng.uniform(0.85, 1.15)),
        vignette=float(rng.uniform(0.0, 0.35)) if rng.random() < 0.5 else 0.0,
        blur=float(rng.uniform(0.3, 0.9)) if rng.random() < 0.3 else 0.0,
    )


def render_photo_scene(
    seed: int,
    index: int,
    lib: PhotoLibrary,
    size: tuple[int, int] = (320, 256),
    views: int = 7,
    kinds: Sequence[str] = KINDS,
    ss: int = 2,
) -> SceneRender:
    """Build and render photographic scene ``index`` of ``seed`` (kind drawn from ``kinds``)."""
    width, height = size
    rng = np.random.default_rng([int(seed), int(index), 0x9407])
    kind = str(kinds[int(rng.integers(len(kinds)))])
    ps = build_photo_scene(rng, lib, kind, width, height, views)
    us1 = np.arange(width, dtype=np.float64)
    vs1 = np.arange(height, dtype=np.float64)
    images: list[np.ndarray] = []
    depths: list[np.ndarray] = []
    for v, cam in enumerate(ps.scene.cameras):
        depth, ids, rays = _cast(ps.scene, cam, us1, vs1)
        if ss > 1:
            offs = (np.arange(ss) + 0.5) / ss - 0.5
            us = (us1[:, None] + offs[None, :]).ravel()
            vs = (vs1[:, None] + offs[None, :]).ravel()
            d2, ids2, rays2 = _cast(ps.scene, cam, us, vs)
            img = (
                _shade(ps.scene, cam, d2, ids2, rays2, sky_offset=0.0, gloss=ps.gloss)
                .reshape(height, ss, width, ss, 3)
                .mean(axis=(1, 3))
            )
        else:
            img = _shade(ps.scene, cam, depth, ids, rays, sky_offset=0.0, gloss=ps.gloss)
        images.append(_camera_response(ps, img, v, rng))
        depths.append(np.where(np.isfinite(depth), depth, 0.0).astype(F32))
    ranges: list[tuple[float, float]] = []
    for d in depths:
        valid = d[d > 0]
        lo, hi = (float(valid.min()), float(valid.max())) if valid.size else (1.0, 10.0)
        ranges.append((max(lo * 0.95 - 0.05, 0.05), hi * 1.03 + 0.05))
    pairs = _view_pairs(depths, ps.scene.cameras)
    return SceneRender(
        images=images, depths=depths, cameras=ps.scene.cameras, depth_ranges=ranges, pairs=pairs
    )


# ----------------------------------------------------------------------------------------------------------
# Driver
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Job:
    out: str
    seed: int
    index: int
    size: tuple[int, int]
    views: int
    kinds: tuple[str, ...]
    photos: tuple[str, ...]


def _run_job(job: _Job) -> tuple[int, float]:
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    lib = PhotoLibrary(paths=[Path(p) for p in job.photos])
    render = render_photo_scene(job.seed, job.index, lib, job.size, job.views, job.kinds)
    write_scene(Path(job.out) / f"scene_{job.index:04d}", render, generator="cdsmvs.synth_photo")
    return job.index, time.perf_counter() - t0


def generate(
    out: str | os.PathLike[str],
    scenes: int,
    lib: PhotoLibrary,
    seed: int = 0,
    size: tuple[int, int] = (320, 256),
    views: int = 7,
    kinds: Sequence[str] = KINDS,
    start: int = 0,
    workers: int = 1,
    verbose: bool = False,
) -> list[Path]:
    """Render photographic scenes ``start .. start+scenes-1`` into ``out``; returns their folders."""
    if views < 2:
        raise ValueError("need at least 2 views")
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise ValueError(f"unknown scene kinds {bad}: expected some of {', '.join(KINDS)}")
    Path(out).mkdir(parents=True, exist_ok=True)
    photos = tuple(str(p) for p in lib.paths)
    jobs = [_Job(str(out), seed, i, size, views, tuple(kinds), photos) for i in range(start, start + scenes)]
    if workers <= 1 or len(jobs) <= 1:
        results = map(_run_job, jobs)
    else:
        pool = mp.get_context("spawn").Pool(workers)
        results = pool.imap_unordered(_run_job, jobs)
    _report(results, len(jobs), verbose)
    if workers > 1 and len(jobs) > 1:
        pool.close()
        pool.join()
    return [Path(out) / f"scene_{j.index:04d}" for j in jobs]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cdsmvs.synth_photo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="output folder (scene_XXXX folders go here)")
    ap.add_argument("--scenes", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start", type=int, default=0, help="index of the first scene (for sharding)")
    ap.add_argument("--size", type=_parse_size, default=(320, 256), help="WxH (default 320x256)")
    ap.add_argument("--views", type=int, default=7)
    ap.add_argument("--photos", action="append", default=[], help="folder of photographs (repeatable)")
    ap.add_argument("--skimage", action="store_true", help="also scikit-image's public-domain/CC0 samples")
    ap.add_argument("--kinds", default=",".join(KINDS), help=f"comma-separated, of {', '.join(KINDS)}")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("-q", "--quiet", action="store_true")
    a = ap.parse_args(argv)
    try:
        lib = PhotoLibrary.from_sources(a.photos, a.skimage)
        kinds = tuple(k.strip() for k in a.kinds.split(",") if k.strip())
        t0 = time.perf_counter()
        generate(a.out, a.scenes, lib, a.seed, a.size, a.views, kinds, a.start, a.workers, not a.quiet)
    except (OSError, ValueError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not a.quiet:
        print(f"{a.scenes} scenes in {time.perf_counter() - t0:.1f}s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
