"""Rendering: ray casting against the primitives, texture lookup, shading and supersampling."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .layout import Scene, ViewCamera, _build_scene
from .pairs import _view_pairs
from .primitives import Rays
from .textures import F32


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
