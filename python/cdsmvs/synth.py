"""Procedural multi-view-stereo training scenes, ray cast with numpy, written in the MVSNet training layout.

Each scene: a textured ground plane inside a textured background dome (sometimes open at the top, giving
pixels without depth), plus boxes, spheres and cylinders with procedural textures (multi-scale value
noise, stripes, checkers, colour blobs, a few texture-less surfaces), Lambertian shading under one
directional light plus ambient light. Views sit on a two-row arc looking at the scene centre, in the manner
of DTU's capture. Units: the cameras are about 3-4.5 units from the scene centre, so depths span roughly
1.5 to 10 units.

Per scene ``DIR/scene_XXXX/``:

* ``images/%08d.jpg`` (or ``.png``): 2x2 supersampled colour image;
* ``cams/%08d_cam.txt``: world-to-camera extrinsic, K, and ``depth_min depth_interval 192 depth_max``
  covering the view's visible depths with a margin;
* ``depths/%08d.pfm``: ground-truth z-depth of the ray through each pixel centre (0 where nothing is hit);
* ``pair.txt``: per view the other views, best first, scored by visible overlap and triangulation angle.

Pixel ``(i, j)`` (row, column) is the point ``u = j, v = i`` in image coordinates (the MVSNet convention:
``K`` maps camera coordinates to pixel indices). Output is deterministic for a seed: scene ``k`` of seed
``s`` depends only on ``(s, k)`` and the options.

Command line: ``python -m cdsmvs.synth --out DIR --scenes N --seed S [--size 640x512] [--views 7]``;
``--tiny`` writes 128x128 scenes with 3 views (for tests).
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .io import Cam, atomic_write_bytes, write_cam, write_pair, write_pfm

F32 = np.float32
NUM_DEPTH = 192

__all__ = [
    "SceneRender",
    "ViewCamera",
    "generate",
    "main",
    "render_scene",
    "write_scene",
]


# ----------------------------------------------------------------------------------------------------------
# Procedural textures (float32 RGB, S x S, tileable)
# ----------------------------------------------------------------------------------------------------------


def _tileable_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Value noise with ``cells x cells`` random lattice values, bicubic, periodic with period ``size``."""
    cells = max(2, min(cells, size))
    scale = size // cells
    grid = rng.random((cells, cells), dtype=F32)
    pad = 2
    g = np.pad(grid, pad, mode="wrap")
    big = cv2.resize(g, ((cells + 2 * pad) * scale,) * 2, interpolation=cv2.INTER_CUBIC)
    out = big[pad * scale : pad * scale + cells * scale, pad * scale : pad * scale + cells * scale]
    if out.shape[0] != size:
        out = cv2.resize(np.ascontiguousarray(out), (size, size), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(out)


def _fbm(rng: np.random.Generator, size: int, base_cells: int, persistence: float) -> np.ndarray:
    """Multi-octave value noise normalised to [0, 1]."""
    acc = np.zeros((size, size), dtype=F32)
    amp = 1.0
    cells = base_cells
    while cells <= size // 2:
        acc += F32(amp) * _tileable_noise(rng, size, cells)
        amp *= persistence
        cells *= 2
    lo, hi = float(acc.min()), float(acc.max())
    return (acc - F32(lo)) / F32(max(hi - lo, 1e-6))


def _random_colours(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` colours, fairly saturated and not too dark, via HSV."""
    h = rng.random(n)
    s = rng.uniform(0.25, 0.95, n)
    v = rng.uniform(0.35, 1.0, n)
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)]
    out = np.empty((n, 3))
    for k in range(n):
        r, g, b = table[i[k]]
        out[k] = (r[k], g[k], b[k])
    return out.astype(F32)


def _ramp(values: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """Map values in [0, 1] through a piecewise-linear colour ramp."""
    xs = np.linspace(0.0, 1.0, len(colours))
    out = np.empty(values.shape + (3,), dtype=F32)
    for c in range(3):
        out[..., c] = np.interp(values, xs, colours[:, c]).astype(F32)
    return out


def _blur_wrap(img: np.ndarray, sigma: float) -> np.ndarray:
    pad = int(math.ceil(3 * sigma)) + 1
    p = np.pad(img, ((pad, pad), (pad, pad), (0, 0)), mode="wrap")
    b = cv2.GaussianBlur(p, (0, 0), sigma)
    return np.ascontiguousarray(b[pad:-pad, pad:-pad])


def _texture(rng: np.random.Generator, kind: str, size: int) -> np.ndarray:
    """One tileable ``size x size`` RGB texture of the given kind."""
    if kind == "flat":
        return np.broadcast_to(_random_colours(rng, 1)[0], (4, 4, 3)).astype(F32).copy()
    yy, xx = np.mgrid[0:size, 0:size].astype(F32)
    if kind == "noise":
        n = _fbm(rng, size, int(rng.choice([2, 4, 8])), float(rng.uniform(0.45, 0.7)))
        tex = _ramp(n, _random_colours(rng, int(rng.integers(2, 5))))
    elif kind == "colour_noise":
        chans = [_fbm(rng, size, int(rng.choice([2, 4])), float(rng.uniform(0.45, 0.65))) for _ in range(3)]
        tex = np.stack(chans, axis=-1) * F32(rng.uniform(0.6, 1.0)) + F32(rng.uniform(0.0, 0.3))
    elif kind == "stripes":
        n1, n2 = (int(v) for v in rng.integers(-6, 7, 2))
        if n1 == 0 and n2 == 0:
            n1 = 4
        warp = _fbm(rng, size, 2, 0.5) * F32(rng.uniform(0.0, 3.0))
        phase = F32(2 * np.pi / size) * (n1 * xx + n2 * yy) + F32(2 * np.pi) * warp
        s = F32(0.5) + F32(0.5) * np.sin(phase)
        s = np.clip((s - F32(0.5)) * F32(rng.uniform(1.0, 4.0)) + F32(0.5), 0.0, 1.0)
        c = _random_colours(rng, 2)
        tex = c[0] * (1 - s)[..., None] + c[1] * s[..., None]
    elif kind == "checker":
        n = int(rng.choice([4, 6, 8, 12, 16]))
        cell = size / n
        s = ((np.floor(xx / F32(cell)) + np.floor(yy / F32(cell))) % 2).astype(F32)
        c = _random_colours(rng, 2)
        tex = c[0] * (1 - s)[..., None] + c[1] * s[..., None]
        tex = _blur_wrap(tex, 0.7)
    elif kind == "blobs":
        tex = np.empty((size, size, 3), dtype=F32)
        tex[:] = _random_colours(rng, 1)[0]
        count = int(rng.integers(15, 60))
        cols = _random_colours(rng, count)
        for k in range(count):
            sigma = float(rng.uniform(0.015, 0.08)) * size
            rad = int(3 * sigma) + 1
            cy, cx = (float(v) for v in rng.uniform(0, size, 2))
            iy = np.arange(int(cy) - rad, int(cy) + rad + 1)
            ix = np.arange(int(cx) - rad, int(cx) + rad + 1)
            g = np.exp(-((iy[:, None] - cy) ** 2 + (ix[None, :] - cx) ** 2) / (2 * sigma * sigma)).astype(F32)
            if rng.random() < 0.5:  # hard-edged disc instead of a soft blob
                g = (g > 0.3).astype(F32)
            sub = np.ix_(iy % size, ix % size)
            patch = tex[sub]
            tex[sub] = patch * (1 - g)[..., None] + cols[k] * g[..., None]
    else:
        raise ValueError(f"unknown texture kind {kind!r}")
    # Fine detail everywhere (except texture-less surfaces) so that matching has something to lock on to.
    detail = _fbm(rng, size, max(4, size // 32), 0.6)
    tex = tex * (F32(0.8) + F32(0.4) * detail)[..., None]
    return np.clip(tex, 0.0, 1.0).astype(F32)


TEXTURE_KINDS = ("noise", "colour_noise", "stripes", "checker", "blobs")


def _pick_texture(rng: np.random.Generator, size: int, flat_prob: float) -> np.ndarray:
    if rng.random() < flat_prob:
        return _texture(rng, "flat", size)
    kind = str(rng.choice(TEXTURE_KINDS, p=[0.3, 0.15, 0.2, 0.15, 0.2]))
    return _texture(rng, kind, size)


# ----------------------------------------------------------------------------------------------------------
# Primitives: analytic ray intersection (shared origin, many directions) and surface parameterisation
# ----------------------------------------------------------------------------------------------------------

Rays = tuple[np.ndarray, np.ndarray, np.ndarray]  # dx, dy, dz: float32 arrays, camera-z component 1


def _rotz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass
class Primitive:
    """Base: a textured surface. ``texture`` is tileable; ``density`` is texels per world unit."""

    texture: np.ndarray
    density: float

    def bound(self) -> tuple[np.ndarray, float] | None:
        """Bounding sphere (centre, radius), or None for unbounded surfaces."""
        return None

    def intersect(self, o: np.ndarray, rays: Rays) -> np.ndarray:
        raise NotImplementedError

    def surface(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World normals ``(N, 3)`` and texture coordinates ``u, v`` (texels) of hit points ``p (N, 3)``."""
        raise NotImplementedError


def _local_rays(rot: np.ndarray, rays: Rays) -> Rays:
    """Directions in a local frame: ``R^T d`` for a local-to-world rotation ``R``."""
    dx, dy, dz = rays
    r = rot.astype(F32)
    return (
        r[0, 0] * dx + r[1, 0] * dy + r[2, 0] * dz,
        r[0, 1] * dx + r[1, 1] * dy + r[2, 1] * dz,
        r[0, 2] * dx + r[1, 2] * dy + r[2, 2] * dz,
    )


@dataclass
class GroundPlane(Primitive):
    """The plane ``z = 0`` seen from above, limited to a disc of ``radius`` around the origin."""

    offset: tuple[float, float] = (0.0, 0.0)
    radius: float = math.inf

    def intersect(self, o: np.ndarray, rays: Rays) -> np.ndarray:
        dx, dy, dz = rays
        with np.errstate(divide="ignore", invalid="ignore"):
            t = F32(-o[2]) / dz
        t[~(t > 0)] = np.inf
        if math.isfinite(self.radius):
            x = F32(o[0]) + t * dx
            y = F32(o[1]) + t * dy
            with np.errstate(invalid="ignore"):
                t[x * x + y * y > F32(self.radius**2)] = np.inf
        return t

    def surface(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = np.zeros_like(p)
        n[:, 2] = 1.0
        d = F32(self.density)
        return n, p[:, 0] * d + F32(self.offset[0]), p[:, 1] * d + F32(self.offset[1])


@dataclass
class Dome(Primitive):
    """Inside of a sphere around the scene; hits above ``z_cut`` are dropped (open sky)."""

    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radius: float = 8.0
    z_cut: float = math.inf
    repeats: int = 4

    def intersect(self, o: np.ndarray, rays: Rays) -> np.ndarray:
        dx, dy, dz = rays
        oc = (o - self.centre).astype(F32)
        a = dx * dx + dy * dy + dz * dz
        b = dx * oc[0] + dy * oc[1] + dz * oc[2]
        c = F32(float(oc @ oc) - self.radius**2)
        disc = b * b - a * c
        with np.errstate(invalid="ignore"):
            t = (np.sqrt(disc) - b) / a
        t[~(t > 0)] = np.inf
        if math.isfinite(self.z_cut):
            z = F32(o[2]) + t * dz
            t[z > self.z_cut] = np.inf
        return t

    def surface(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q = p - self.centre.astype(F32)
        n = -q / F32(self.radius)
        lon = np.arctan2(q[:, 1], q[:, 0])
        lat = np.arcsin(np.clip(q[:, 2] / F32(self.radius), -1.0, 1.0))
        size = self.texture.shape[1]
        u = lon * F32(size * self.repeats / (2 * np.pi))
        v = lat * F32(size * self.repeats / (2 * np.pi))
        return n, u, v


@dataclass
class Sphere(Primitive):
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radius: float = 0.5
    rot: np.ndarray = field(default_factory=lambda: np.eye(3))  # texture orientation
    repeats: int = 1

    def bound(self) -> tuple[np.ndarray, float] | None:
        return self.centre, self.radius

    def intersect(self, o: np.ndarray, rays: Rays) -> np.ndarray:
        dx, dy, dz = rays
        oc = (o - self.centre).astype(F32)
        a = dx * dx + dy * dy + dz * dz
        b = dx * oc[0] + dy * oc[1] + dz * oc[2]
        c = F32(float(oc @ oc) - self.radius**2)
        disc = b * b - a * c
        with np.errstate(invalid="ignore"):
            t = (-b - np.sqrt(disc)) / a
        t[~(t > 0)] = np.inf
        return t

    def surface(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = (p - self.centre.astype(F32)) / F32(self.radius)
        q = n @ self.rot.astype(F32)  # local direction
        lon = np.arctan2(q[:, 1], q[:, 0])
        lat = np.arcsin(np.clip(q[:, 2], -1.0, 1.0))
        size = self.texture.shape[1]
        u = lon * F32(size * self.repeats / (2 * np.pi))
        v = lat * F32(size * self.repeats / (2 * np.pi))
        return n, u, v


@dataclass
class Box(Primitive):
    """Oriented box: ``world = rot @ local + centre``, ``|local| <= half`` per axis."""

    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    half: np.ndarray = field(default_factory=lambda: np.full(3, 0.5))
    rot: np.ndarray = field(default_factory=lambda: np.eye(3))
    face_offsets: np.ndarray = field(default_factory=lambda: np.zeros((6, 2)))

    def bound(self) -> tuple[np.ndarray, float] | None:
        return self.centre, float(np.linalg.norm(self.half))

    def intersect(self, o: np.ndarray, rays: Rays) -> np.ndarray:
        ol = (self.rot.T @ (o - self.centre)).astype(F32)
        dl = _local_rays(self.rot, rays)
        tmin = np.full(dl[0].shape, -np.inf, dtype=F32)
        tmax = np.full(dl[0].shape, np.inf, dtype=F32)
        for ax in range(3):
            d = dl[ax]
            d = np.where(np.abs(d) < 1e-12, F32(1e-12), d)
            inv = F32(1.0) / d
            t1 = (F32(-self.half[ax]) - ol[ax]) * inv
            t2 = (F32(self.half[ax]) - ol[ax]) * inv
            np.maximum(tmin, np.minimum(t1, t2), out=tmin)
            np.minimum(tmax, np.maximum(t1, t2), out=tmax)
        hit = (tmax >= tmin) & (tmin > 0)
        tmin[~hit] = np.inf
        return tmin

    def surface(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rot = self.rot.astype(F32)
        q = (p - self.centre.astype(F32)) @ rot  # local coordinates
        rel = np.abs(q) / self.half.astype(F32)
        axis = np.argmax(rel, axis=1)
        sign = np.sign(q[np.arange(len(q)), axis]).astype(F32)
        nl = np.zeros_like(q)
        nl[np.arange(len(q)), axis] = sign
        n = nl @ rot.T
        face = axis * 2 + (sign > 0)
        ua = np.array([1, 0, 0])[axis]
        va = np.array([2, 2, 1])[axis]
        idx = np.arange(len(q))
        d = F32(self.density)
        offs = self.face_offsets.astype(F32)[face]
        u = q[idx, ua] * d + offs[:, 0]
        v = q[idx, va] * d + offs[:, 1]
        return n, u, v


@dataclass
class Cylinder(Primitive):
    """Capped cylinder along the local z axis: ``world = rot @ local + centre``."""

    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radius: float = 0.3
    half_height: float = 0.5
    rot: np.ndarray = field(default_factory=lambda: np.eye(3))
    repeats: int = 1

    def bound(self) -> tuple[np.ndarray, float] | None:
        return self.centre, math.hypot(self.radius, self.half_height)

    def intersect(self, o: np.ndarray, rays: Rays) -> np.ndarray:
        ol = (self.rot.T @ (o - self.centre)).astype(F32)
        dx, dy, dz = _local_rays(self.rot, rays)
        r2 = F32(self.radius**2)
        hh = F32(self.half_height)
        a = dx * dx + dy * dy
        b = dx * ol[0] + dy * ol[1]
        c = F32(float(ol[0] ** 2 + ol[1] ** 2) - self.radius**2)
        disc = b * b - a * c
        with np.errstate(invalid="ignore", divide="ignore"):
            ts = (-b - np.sqrt(disc)) / a
            zs = ol[2] + ts * dz
            side_ok = (ts > 0) & (np.abs(zs) <= hh)
            t = np.where(side_ok, ts, F32(np.inf))
            for zc in (hh, -hh):
                tc = (zc - ol[2]) / dz
                xc = ol[0] + tc * dx
                yc = ol[1] + tc * dy
                ok = (tc > 0) & (xc * xc + yc * yc <= r2) & (tc < t)
                t = np.where(ok, tc, t)
        return t.astype(F32)

    def surface(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rot = self.rot.astype(F32)
        q = (p - self.centre.astype(F32)) @ rot
        rho = np.sqrt(q[:, 0] ** 2 + q[:, 1] ** 2)
        # Cap when the point is (numerically) on a cap plane and well inside the rim.
        cap = (np.abs(q[:, 2]) >= F32(self.half_height) * F32(1 - 1e-4)) & (
            rho <= F32(self.radius) * F32(1 - 1e-4)
        )
        nl = np.zeros_like(q)
        nl[:, 0] = np.where(cap, 0.0, q[:, 0] / np.maximum(rho, F32(1e-9)))
        nl[:, 1] = np.where(cap, 0.0, q[:, 1] / np.maximum(rho, F32(1e-9)))
        nl[:, 2] = np.where(cap, np.sign(q[:, 2]), 0.0)
        n = nl @ rot.T
        size = self.texture.shape[1]
        dens = F32(size * self.repeats / (2 * np.pi * self.radius))
        ang = np.arctan2(q[:, 1], q[:, 0]) * F32(size * self.repeats / (2 * np.pi))
        u = np.where(cap, q[:, 0] * dens + F32(size / 2), ang)
        v = np.where(cap, q[:, 1] * dens, q[:, 2] * dens)
        return n, u, v


# ----------------------------------------------------------------------------------------------------------
# Cameras and scene layout
# ----------------------------------------------------------------------------------------------------------


@dataclass
class ViewCamera:
    """Pinhole camera: ``K`` (3x3), world-to-camera rotation ``R`` and camera centre ``C``."""

    K: np.ndarray
    R: np.ndarray
    C: np.ndarray

    @property
    def extrinsic(self) -> np.ndarray:
        e = np.eye(4)
        e[:3, :3] = self.R
        e[:3, 3] = -self.R @ self.C
        return e

    def project(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World points ``(N, 3)`` to pixel ``u, v`` and depth ``z``."""
        pc = (x - self.C) @ self.R.T
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = pc @ self.K.T
            return uvw[:, 0] / z, uvw[:, 1] / z, z

    def back_project(self, u: np.ndarray, v: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Pixels ``u, v`` at depths ``d`` to world points ``(N, 3)``."""
        kinv = np.linalg.inv(self.K)
        pix = np.stack([u * d, v * d, d], axis=1)
        return (pix @ kinv.T) @ self.R + self.C


def _look_at(centre: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """World-to-camera rotation (rows: right, down, forward) for a camera at ``centre``."""
    f = target - centre
    f /= np.linalg.norm(f)
    up = np.array([0.0, 0.0, 1.0])
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    rot = np.stack([r, d, f])
    cr, sr = math.cos(roll), math.sin(roll)
    roll_m = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return roll_m @ rot


@dataclass
class Scene:
    primitives: list[Primitive]
    cameras: list[ViewCamera]
    light_dir: np.ndarray
    light_colour: np.ndarray
    ambient: float
    diffuse: float
    sky: tuple[np.ndarray, np.ndarray]
    noise_sigma: float


def _build_scene(rng: np.random.Generator, width: int, height: int, n_views: int) -> Scene:
    prims: list[Primitive] = []
    cam_dist = float(rng.uniform(3.2, 4.2))

    # Ground (a disc reaching just past the dome) and background dome.
    dome_r = cam_dist + float(rng.uniform(1.2, 3.0))
    ground_tex = _pick_texture(rng, 512, flat_prob=0.05)
    prims.append(
        GroundPlane(
            texture=ground_tex,
            density=float(rng.uniform(120, 320)),
            offset=(float(rng.uniform(0, 512)), float(rng.uniform(0, 512))),
            radius=dome_r + 0.5,
        )
    )

    z_cut = float(rng.uniform(0.3, 1.2)) if rng.random() < 0.3 else math.inf
    prims.append(
        Dome(
            texture=_pick_texture(rng, 512, flat_prob=0.1),
            density=0.0,
            centre=np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), 0.0]),
            radius=dome_r,
            z_cut=z_cut,
            repeats=int(rng.integers(2, 7)),
        )
    )

    # Objects on (or above) the ground, not overlapping in plan view.
    n_obj = int(rng.integers(4, 10))
    placed: list[tuple[float, float, float]] = []  # x, y, footprint radius
    tries = 0
    while len(placed) < n_obj and tries < 200:
        tries += 1
        kind = str(rng.choice(["box", "sphere", "cylinder", "cylinder_lying"], p=[0.35, 0.3, 0.2, 0.15]))
        yaw = float(rng.uniform(0, 2 * np.pi))
        flat_prob = 0.15
        tex = _pick_texture(rng, 256, flat_prob)
        dens = float(rng.uniform(120, 320))
        prim: Primitive
        if kind == "box":
            half = rng.uniform([0.12, 0.12, 0.1], [0.55, 0.55, 0.6])
            foot = float(np.hypot(half[0], half[1]))
            centre_z = float(half[2])
            prim = Box(
                texture=tex,
                density=dens,
                centre=np.zeros(3),
                half=half,
                rot=_rotz(yaw),
                face_offsets=rng.uniform(0, 256, (6, 2)),
            )
        elif kind == "sphere":
            r = float(rng.uniform(0.18, 0.55))
            foot = r
            centre_z = r + (float(rng.uniform(0.1, 0.8)) if rng.random() < 0.2 else 0.0)
            prim = Sphere(
                texture=tex,
                density=dens,
                radius=r,
                rot=_random_rotation(rng),
                repeats=max(1, round(2 * np.pi * r * dens / 256)),
            )
        else:
            r = float(rng.uniform(0.12, 0.4))
            hh = float(rng.uniform(0.15, 0.7))
            if kind == "cylinder":
                rot = _rotz(yaw)
                foot, centre_z = r, hh
            else:
                rot = _rotz(yaw) @ _rotx(np.pi / 2)
                foot, centre_z = math.hypot(r, hh), r
            prim = Cylinder(
                texture=tex,
                density=dens,
                radius=r,
                half_height=hh,
                rot=rot,
                repeats=max(1, round(2 * np.pi * r * dens / 256)),
            )
        # Position: rejection sampling in a disc.
        for _ in range(20):
            rad = float(np.sqrt(rng.random()) * 1.5)
            ang = float(rng.uniform(0, 2 * np.pi))
            x, y = rad * math.cos(ang), rad * math.sin(ang)
            if all(math.hypot(x - px, y - py) > foot + pf + 0.03 for px, py, pf in placed):
                break
        else:
            continue
        prim.centre = np.array([x, y, centre_z])  # type: ignore[attr-defined]
        placed.append((x, y, foot))
        prims.append(prim)

    # Cameras: two staggered rows on an arc, looking at the scene centre.
    rows = 1 if n_views <= 3 else (2 if n_views <= 12 else 3)
    per_row = [n_views // rows + (1 if r < n_views % rows else 0) for r in range(rows)]
    az0 = float(rng.uniform(0, 2 * np.pi))
    span = math.radians(float(rng.uniform(50, 80)))
    elev0 = float(rng.uniform(20, 30))
    elev_step = float(rng.uniform(12, 20))
    fx = width * float(rng.uniform(0.95, 1.25))
    k = np.array(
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
    target_base = np.array([0.0, 0.0, float(rng.uniform(0.2, 0.5))])
    bounds = [b for b in (p.bound() for p in prims) if b is not None]
    cams: list[ViewCamera] = []
    for r, count in enumerate(per_row):
        elev = math.radians(elev0 + r * elev_step)
        for i in range(count):
            frac = (i + (0.5 if r % 2 else 0.0)) / max(count - (0 if r % 2 else 1), 1)
            az = az0 - span / 2 + span * min(frac, 1.0) + math.radians(float(rng.uniform(-2, 2)))
            el = elev + math.radians(float(rng.uniform(-2, 2)))
            dist = cam_dist * float(rng.uniform(0.95, 1.05))
            target = target_base + rng.uniform(-0.15, 0.15, 3) * np.array([1.0, 1.0, 0.5])
            while True:
                c = target + dist * np.array(
                    [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
                )
                if all(np.linalg.norm(c - bc) > br + 0.3 for bc, br in bounds) or dist > dome_r - 0.5:
                    break
                dist += 0.1
            roll = math.radians(float(rng.uniform(-3, 3)))
            cams.append(ViewCamera(K=k.copy(), R=_look_at(c, target, roll), C=c))

    light = np.array([math.cos(a := float(rng.uniform(0, 2 * np.pi))), math.sin(a), 0.0])
    le = math.radians(float(rng.uniform(30, 75)))
    light = np.array([light[0] * math.cos(le), light[1] * math.cos(le), math.sin(le)])
    ambient = float(rng.uniform(0.25, 0.45))
    sky = (_random_colours(rng, 1)[0], _random_colours(rng, 1)[0])
    return Scene(
        primitives=prims,
        cameras=cams,
        light_dir=light,
        light_colour=np.clip(1.0 - rng.uniform(0, 0.15, 3), 0, 1),
        ambient=ambient,
        diffuse=1.0 - ambient * 0.5,
        sky=sky,
        noise_sigma=float(rng.uniform(0.002, 0.01)),
    )


# ----------------------------------------------------------------------------------------------------------
# Rendering
# ----------------------------------------------------------------------------------------------------------


def _rays(cam: ViewCamera, us: np.ndarray, vs: np.ndarray) -> Rays:
    """World directions with camera-z component 1 (so the ray parameter is the z-depth)."""
    k = cam.K
    b = ((vs - k[1, 2]) / k[1, 1])[:, None]
    a = ((us[None, :] - k[0, 2]) - k[0, 1] * b) / k[0, 0]
    rt = cam.R.T
    a32, b32 = a.astype(F32), b.astype(F32)
    shape = (len(vs), len(us))
    return tuple(  # type: ignore[return-value]
        np.broadcast_to(F32(rt[i, 0]) * a32 + F32(rt[i, 1]) * b32 + F32(rt[i, 2]), shape).copy()
        for i in range(3)
    )


def _screen_rect(
    cam: ViewCamera, bound: tuple[np.ndarray, float] | None, us: np.ndarray, vs: np.ndarray
) -> tuple[slice, slice] | None:
    """Sample rows/columns whose rays may hit the bounding sphere; None when it is off screen."""
    full = (slice(0, len(vs)), slice(0, len(us)))
    if bound is None:
        return full
    c, r = bound
    corners = c + r * np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    u, v, z = cam.project(corners)
    if np.any(z <= 1e-3):
        return full
    j0 = int(np.searchsorted(us, u.min() - 1.0))
    j1 = int(np.searchsorted(us, u.max() + 1.0))
    i0 = int(np.searchsorted(vs, v.min() - 1.0))
    i1 = int(np.searchsorted(vs, v.max() + 1.0))
    if j1 <= j0 or i1 <= i0:
        return None
    return slice(i0, i1), slice(j0, j1)


def _cast(
    scene: Scene, cam: ViewCamera, us: np.ndarray, vs: np.ndarray
) -> tuple[np.ndarray, np.ndarray, Rays]:
    """Nearest hit per ray: depth (inf: none), primitive id (-1: none), ray directions."""
    rays = _rays(cam, us, vs)
    shape = rays[0].shape
    best = np.full(shape, np.inf, dtype=F32)
    ids = np.full(shape, -1, dtype=np.int16)
    o = cam.C
    for k, prim in enumerate(scene.primitives):
        rect = _screen_rect(cam, prim.bound(), us, vs)
        if rect is None:
            continue
        sub: Rays = (rays[0][rect], rays[1][rect], rays[2][rect])
        t = prim.intersect(o, sub)
        b = best[rect]
        upd = t < b
        b[upd] = t[upd]
        ids[rect][upd] = k
    return best, ids, rays


def _sample_texture(tex: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping texture lookup at texel coordinates ``u, v`` (1-D) -> ``(N, 3)``."""
    n = len(u)
    if n == 0:
        return np.zeros((0, 3), dtype=F32)
    h, w = tex.shape[:2]
    cols = 2048
    rows = (n + cols - 1) // cols
    mu = np.zeros(rows * cols, dtype=F32)
    mv = np.zeros(rows * cols, dtype=F32)
    mu[:n] = np.mod(u, F32(w))
    mv[:n] = np.mod(v, F32(h))
    out = cv2.remap(
        tex,
        mu.reshape(rows, cols),
        mv.reshape(rows, cols),
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_WRAP,
    )
    return out.reshape(-1, 3)[:n]


def _shade(
    scene: Scene,
    cam: ViewCamera,
    depth: np.ndarray,
    ids: np.ndarray,
    rays: Rays,
    sky_offset: float = 0.5,
    gloss: dict[int, tuple[float, float]] | None = None,
) -> np.ndarray:
    """Lambertian colour image ``(H, W, 3)`` float32 for the hits in ``depth``/``ids``.

    ``sky_offset`` places the sky gradient; ``gloss`` maps a primitive index to ``(strength, power)`` of a
    Blinn-Phong specular lobe added on its lit side (:mod:`cdsmvs.synth_photo`'s glossy surfaces).
    """
    shape = depth.shape
    img = np.empty(shape + (3,), dtype=F32)
    flat_ids = ids.ravel()
    flat_img = img.reshape(-1, 3)
    dirs = [r.ravel() for r in rays]
    o = cam.C.astype(F32)
    light = scene.light_dir.astype(F32)
    lc = scene.light_colour.astype(F32)
    # Sky for rays without a hit: a vertical gradient.
    sky_idx = np.flatnonzero(flat_ids < 0)
    if len(sky_idx):
        dz = dirs[2][sky_idx]
        norm = np.sqrt(dirs[0][sky_idx] ** 2 + dirs[1][sky_idx] ** 2 + dz * dz)
        lift = dz / norm * 2
        if sky_offset:
            lift = lift + sky_offset
        s = np.clip(lift, 0, 1)[:, None]
        flat_img[sky_idx] = scene.sky[0] * (1 - s) + scene.sky[1] * s
    for k, prim in enumerate(scene.primitives):
        idx = np.flatnonzero(flat_ids == k)
        if len(idx) == 0:
            continue
        t = depth.ravel()[idx]
        p = np.stack([o[i] + t * dirs[i][idx] for i in range(3)], axis=1)
        n, u, v = prim.surface(p)
        albedo = _sample_texture(prim.texture, u, v)
        lam = np.clip(n @ light, 0.0, 1.0)
        shade = F32(scene.ambient) + F32(scene.diffuse) * lam
        col = albedo * shade[:, None] * lc
        if gloss and k in gloss:
            strength, power = gloss[k]
            d = np.stack([dirs[i][idx] for i in range(3)], axis=1)
            view = -d / np.linalg.norm(d, axis=1, keepdims=True)
            half = view + light
            half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), F32(1e-6))
            spec = np.clip(np.sum(n * half, axis=1), 0.0, 1.0) ** F32(power) * F32(strength)
            col = col + (spec * (lam > 0))[:, None] * lc
        flat_img[idx] = col
    return img


@dataclass
class SceneRender:
    """A rendered scene: per view an RGB image (float32 in [0, 1]), GT depth and camera."""

    images: list[np.ndarray]
    depths: list[np.ndarray]
    cameras: list[ViewCamera]
    depth_ranges: list[tuple[float, float]]  # (depth_min, depth_max) written to the cam files
    pairs: list[tuple[int, list[tuple[int, float]]]]


def _view_pairs(
    depths: Sequence[np.ndarray], cams: Sequence[ViewCamera], max_src: int = 10
) -> list[tuple[int, list[tuple[int, float]]]]:
    """Rank the other views of each view by the visible fraction of its surface, weighted by the
    triangulation angle (a piecewise Gaussian around 5 degrees, as in MVSNet's view selection)."""
    out: list[tuple[int, list[tuple[int, float]]]] = []
    for i, (di, ci) in enumerate(zip(depths, cams, strict=True)):
        h, w = di.shape
        step = max(1, min(h, w) // 48)
        vv, uu = np.mgrid[0:h:step, 0:w:step]
        d = di[vv, uu].ravel()
        ok = d > 0
        total = max(int(ok.sum()), 1)
        x = ci.back_project(uu.ravel()[ok].astype(float), vv.ravel()[ok].astype(float), d[ok].astype(float))
        scores: list[tuple[int, float]] = []
        for j, (dj, cj) in enumerate(zip(depths, cams, strict=True)):
            if j == i:
                continue
            u, v, z = cj.project(x)
            ju, iv = np.rint(u), np.rint(v)
            inside = (z > 0) & (ju >= 0) & (ju < dj.shape[1]) & (iv >= 0) & (iv < dj.shape[0])
            vis = np.zeros(len(x), dtype=bool)
            if inside.any():
                dz = dj[iv[inside].astype(int), ju[inside].astype(int)]
                vis[inside] = (dz > 0) & (np.abs(dz - z[inside]) < 0.01 * z[inside])
            if vis.any():
                a = x[vis] - ci.C
                b = x[vis] - cj.C
                cosang = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
                theta = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
                sigma = np.where(theta <= 5.0, 1.0, 10.0)
                score = float(np.exp(-((theta - 5.0) ** 2) / (2 * sigma**2)).sum() / total)
            else:
                score = 0.0
            scores.append((j, round(score, 4)))
        scores.sort(key=lambda s: (-s[1], s[0]))
        out.append((i, scores[:max_src]))
    return out


def render_scene(
    seed: int, index: int, size: tuple[int, int] = (640, 512), views: int = 7, ss: int = 2
) -> SceneRender:
    """Build and render scene ``index`` of ``seed`` at ``size = (W, H)`` with ``views`` cameras.

    ``ss`` is the supersampling factor per axis for the colour image (1 disables it); depth is always the
    z-depth of the ray through the pixel centre.
    """
    width, height = size
    rng = np.random.default_rng([int(seed), int(index), 0x5CE4E])
    scene = _build_scene(rng, width, height, views)
    us1 = np.arange(width, dtype=np.float64)
    vs1 = np.arange(height, dtype=np.float64)
    images: list[np.ndarray] = []
    depths: list[np.ndarray] = []
    for cam in scene.cameras:
        depth, ids, rays = _cast(scene, cam, us1, vs1)
        if ss > 1:
            offs = (np.arange(ss) + 0.5) / ss - 0.5
            us = (us1[:, None] + offs[None, :]).ravel()
            vs = (vs1[:, None] + offs[None, :]).ravel()
            d2, ids2, rays2 = _cast(scene, cam, us, vs)
            img = _shade(scene, cam, d2, ids2, rays2)
            img = img.reshape(height, ss, width, ss, 3).mean(axis=(1, 3))
        else:
            img = _shade(scene, cam, depth, ids, rays)
        img = img + rng.normal(0.0, scene.noise_sigma, img.shape).astype(F32)
        images.append(np.clip(img, 0.0, 1.0).astype(F32))
        depths.append(np.where(np.isfinite(depth), depth, 0.0).astype(F32))
    ranges: list[tuple[float, float]] = []
    for d in depths:
        valid = d[d > 0]
        if valid.size == 0:
            lo, hi = 1.0, 10.0
        else:
            lo, hi = float(valid.min()), float(valid.max())
        ranges.append((max(lo * 0.95 - 0.05, 0.05), hi * 1.03 + 0.05))
    pairs = _view_pairs(depths, scene.cameras)
    return SceneRender(images=images, depths=depths, cameras=scene.cameras, depth_ranges=ranges, pairs=pairs)


def write_scene(scene_dir: Path, render: SceneRender, ext: str = "jpg", jpeg_quality: int = 95) -> None:
    """Write a rendered scene in the MVSNet training layout under ``scene_dir``."""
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
    ss: int
    ext: str


def _run_job(job: _Job) -> tuple[int, float]:
    t0 = time.perf_counter()
    render = render_scene(job.seed, job.index, job.size, job.views, job.ss)
    write_scene(Path(job.out) / f"scene_{job.index:04d}", render, ext=job.ext)
    return job.index, time.perf_counter() - t0


def _worker_init() -> None:
    cv2.setNumThreads(1)


def generate(
    out: str | os.PathLike[str],
    scenes: int,
    seed: int = 0,
    size: tuple[int, int] = (640, 512),
    views: int = 7,
    start: int = 0,
    workers: int | None = None,
    ss: int = 2,
    ext: str = "jpg",
    verbose: bool = False,
) -> list[Path]:
    """Render scenes ``start .. start+scenes-1`` into ``out``; returns their directories."""
    if views < 2:
        raise ValueError("need at least 2 views")
    out_path = Path(out)
    out_path.mkdir(parents=True, exist_ok=True)
    jobs = [_Job(str(out_path), seed, i, size, views, ss, ext) for i in range(start, start + scenes)]
    if workers is None:
        workers = min(len(jobs), os.cpu_count() or 1)
    if workers <= 1 or len(jobs) <= 1:
        threads = cv2.getNumThreads()
        _worker_init()
        try:
            _report(map(_run_job, jobs), len(jobs), verbose)
        finally:
            cv2.setNumThreads(threads)
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_worker_init) as pool:
            _report(pool.imap_unordered(_run_job, jobs), len(jobs), verbose)
    return [out_path / f"scene_{j.index:04d}" for j in jobs]


def _report(results: Iterable[tuple[int, float]], total: int, verbose: bool) -> None:
    for n, (index, secs) in enumerate(results, 1):
        if verbose:
            print(f"[{n}/{total}] scene_{index:04d} {secs:.2f}s", file=sys.stderr, flush=True)


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"size must be WxH, got {text!r}") from e
    if w < 8 or h < 8:
        raise argparse.ArgumentTypeError(f"size too small: {text!r}")
    return w, h


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cdsmvs.synth", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="output directory (scene_XXXX folders go here)")
    ap.add_argument("--scenes", type=int, default=1, help="number of scenes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start", type=int, default=0, help="index of the first scene (for sharding)")
    ap.add_argument("--size", type=_parse_size, default=None, help="WxH (default 640x512)")
    ap.add_argument("--views", type=int, default=None, help="views per scene (default 7)")
    ap.add_argument("--ss", type=int, default=2, help="supersampling per axis for colour (1: off)")
    ap.add_argument("--ext", choices=["jpg", "png"], default="jpg")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    ap.add_argument("--tiny", action="store_true", help="test scenes: 128x128, 3 views (unless given)")
    ap.add_argument("-q", "--quiet", action="store_true")
    args = ap.parse_args(argv)
    size = args.size or ((128, 128) if args.tiny else (640, 512))
    views = args.views or (3 if args.tiny else 7)
    t0 = time.perf_counter()
    generate(
        args.out,
        args.scenes,
        seed=args.seed,
        size=size,
        views=views,
        start=args.start,
        workers=args.workers,
        ss=args.ss,
        ext=args.ext,
        verbose=not args.quiet,
    )
    if not args.quiet:
        print(f"{args.scenes} scenes in {time.perf_counter() - t0:.1f}s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
