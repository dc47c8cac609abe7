"""Procedural textures: float32 RGB, ``S x S``, tileable (value noise, stripes, checkers, blobs)."""

from __future__ import annotations

import math

import cv2
import numpy as np

F32 = np.float32  # the renderer computes in float32 throughout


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
