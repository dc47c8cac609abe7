"""Primitives: analytic ray intersection (one origin, many directions) and surface parameterisation."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .textures import F32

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
