"""Tests for cdsmvs.synth: layout, determinism, and depth maps consistent with the cameras."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from cdsmvs.io import base_depth_range, load_image, read_cam, read_pair, read_pfm
from cdsmvs.synth import generate, main, render_scene


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_tiny_cli_layout(tmp_path: Path) -> None:
    assert (
        main(["--out", str(tmp_path), "--scenes", "2", "--seed", "3", "--tiny", "--workers", "1", "-q"]) == 0
    )
    for s in ("scene_0000", "scene_0001"):
        d = tmp_path / s
        pairs = read_pair(d / "pair.txt")
        assert [ref for ref, _ in pairs] == [0, 1, 2]
        for ref, srcs in pairs:
            assert sorted(i for i, _ in srcs) == sorted({0, 1, 2} - {ref})
            scores = [sc for _, sc in srcs]
            assert scores == sorted(scores, reverse=True)
        for v in range(3):
            img = load_image(d / "images" / f"{v:08d}.jpg")
            assert img.shape == (128, 128, 3)
            depth = read_pfm(d / "depths" / f"{v:08d}.pfm")
            assert depth.shape == (128, 128) and depth.dtype == np.float32
            cam = read_cam(d / "cams" / f"{v:08d}_cam.txt")
            assert cam.num_depth == 192 and cam.depth_max is not None
            assert cam.depth_min is not None and cam.depth_interval is not None
            assert cam.depth_max == pytest.approx(cam.depth_min + 192 * cam.depth_interval)
            valid = depth[depth > 0]
            assert valid.size > 0.5 * depth.size  # the dome catches most rays
            dmin, _, dmax = base_depth_range(cam)
            assert dmin < valid.min() and valid.max() < dmax  # base hypotheses cover the visible depths
            assert 0.5 < valid.min() and valid.max() < 15.0
            assert img.std() > 0.05  # textured, not blank
        # The marker that keeps cdsmvs-run from suggesting the published weights for our scenes.
        assert json.loads((d / "synthetic.json").read_text())["generator"] == "cdsmvs.synth"


def test_deterministic_for_seed(tmp_path: Path) -> None:
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    generate(a, 1, seed=11, size=(96, 80), views=3, workers=1)
    generate(b, 1, seed=11, size=(96, 80), views=3, workers=1)
    generate(c, 1, seed=12, size=(96, 80), views=3, workers=1)
    fa, fb, fc = _files(a), _files(b), _files(c)
    assert len(fa) == 2 + 3 * 3  # pair.txt and synthetic.json, 3 files a view
    assert fa == fb
    assert fa["scene_0000/images/00000000.jpg"] != fc["scene_0000/images/00000000.jpg"]
    # a scene depends only on (seed, index): rendering index 1 alone equals index 1 of a 2-scene run
    generate(tmp_path / "d", 2, seed=11, size=(96, 80), views=3, workers=1)
    generate(tmp_path / "e", 1, seed=11, size=(96, 80), views=3, start=1, workers=1)
    assert _files(tmp_path / "d" / "scene_0001") == _files(tmp_path / "e" / "scene_0001")


@pytest.mark.parametrize("seed", [0, 5, 8])
def test_depth_consistent_with_cameras(tmp_path: Path, seed: int) -> None:
    """Back-project view 0's GT depth, project into view 1, compare with view 1's GT (files as written)."""
    generate(tmp_path, 1, seed=seed, size=(192, 160), views=3, workers=1)
    d = tmp_path / "scene_0000"
    cams = [read_cam(d / "cams" / f"{v:08d}_cam.txt") for v in range(2)]
    depths = [read_pfm(d / "depths" / f"{v:08d}.pfm") for v in range(2)]
    h, w = depths[0].shape
    vv, uu = np.nonzero(depths[0] > 0)
    z0 = depths[0][vv, uu].astype(np.float64)
    k0, e0 = cams[0].intrinsic, cams[0].extrinsic
    k1, e1 = cams[1].intrinsic, cams[1].extrinsic
    pc = np.linalg.inv(k0) @ np.stack([uu * z0, vv * z0, z0])
    xw = np.linalg.inv(e0) @ np.vstack([pc, np.ones_like(z0)])
    p1 = e1 @ xw
    z1 = p1[2]
    uv = k1 @ p1[:3]
    u1, v1 = uv[0] / uv[2], uv[1] / uv[2]
    iu, iv = np.rint(u1).astype(int), np.rint(v1).astype(int)
    inside = (z1 > 0) & (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
    assert inside.mean() > 0.4
    gt1 = depths[1][iv[inside], iu[inside]]
    rel = np.abs(gt1 - z1[inside]) / z1[inside]
    # Occluded points (another surface nearer in view 1) make gt1 < z1; the rest must agree, except for a
    # few pixels at depth edges (nearest-pixel lookup).
    agree = rel < 0.01
    assert agree.mean() > 0.5
    not_occluded = gt1 >= z1[inside] * 0.99
    assert not_occluded.mean() > 0.5
    assert (agree[not_occluded]).mean() > 0.95
    # Away from depth edges of view 1 (3x3 neighbourhood within 5%), non-occluded points all agree.
    ones = np.ones((3, 3), np.uint8)
    hi, lo = cv2.dilate(depths[1], ones), cv2.erode(depths[1], ones)
    smooth = ((hi - lo) < 0.05 * lo)[iv[inside], iu[inside]] & (lo[iv[inside], iu[inside]] > 0)
    assert (smooth & not_occluded).mean() > 0.5
    assert (agree[smooth & not_occluded]).mean() > 0.99
    # With bilinear lookup the agreeing points match to float precision (well below the 1% tolerance).
    g1 = cv2.remap(
        depths[1],
        u1[inside].astype(np.float32).reshape(1, -1),
        v1[inside].astype(np.float32).reshape(1, -1),
        cv2.INTER_LINEAR,
    ).ravel()
    rel_b = np.abs(g1 - z1[inside]) / z1[inside]
    assert np.median(rel_b[agree]) < 1e-4


def test_render_scene_api() -> None:
    r = render_scene(7, 0, size=(64, 48), views=4, ss=1)
    assert len(r.images) == len(r.depths) == len(r.cameras) == 4
    assert r.images[0].shape == (48, 64, 3) and r.images[0].dtype == np.float32
    assert 0.0 <= float(r.images[0].min()) and float(r.images[0].max()) <= 1.0
    for (lo, hi), dep in zip(r.depth_ranges, r.depths, strict=True):
        valid = dep[dep > 0]
        assert lo < valid.min() and valid.max() < hi
