"""Scene generation: the cameras on an arc and the ground, dome, objects and light, drawn from an rng."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .primitives import Box, Cylinder, Dome, GroundPlane, Primitive, Sphere, _random_rotation, _rotx, _rotz
from .textures import _pick_texture, _random_colours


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
