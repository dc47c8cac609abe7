"""View selection of a rendered scene from its ground-truth depth (what ``pair.txt`` lists)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .layout import ViewCamera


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
