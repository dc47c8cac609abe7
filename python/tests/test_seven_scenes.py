"""The 7-Scenes loader on a few real frames of ../shared/data/seven_scenes, and a short training run on it.

Read in place; skipped with a reason when ../shared is absent (a failure under CI=true).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from conftest import require_shared

from cdsmvs.data import (
    SEVEN_SCENES_COLOUR_BASELINE,
    SEVEN_SCENES_COLOUR_F,
    SEVEN_SCENES_TRAIN,
    SEVEN_SCENES_VAL,
    SevenScenesDataset,
    register_depth_to_colour,
    seven_scenes_colour_cam,
    seven_scenes_depth,
)
from cdsmvs.evaluate import seven_scenes_val_scene
from cdsmvs.io import base_depth_range, read_cam, read_pair
from cdsmvs.losses import cascade_loss
from cdsmvs.synth import generate
from cdsmvs.train import TrainConfig, Trainer, forward_batch

FRAMES = range(0, 40)  # a few frames: their pair lists give every reference >= 2 sources inside


@pytest.fixture(scope="module")
def root() -> Path:
    return require_shared("data", "seven_scenes")


def test_depth_is_metres_in_the_cams_range_and_masked(root: Path) -> None:
    for frame in (0, 17, 33):
        cam = read_cam(root / "cams" / f"{frame:08d}_cam.txt")
        raw = cv2.imread(str(root / "depths" / f"{frame:08d}.png"), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16 and raw.shape == (480, 640)
        metres = raw[raw > 0] / 1000.0
        # The cam file's range is the raw depth's 1st-99th percentile with a 10 % margin, in metres.
        assert cam.depth_min == pytest.approx(0.9 * np.percentile(metres, 1), rel=0.02)
        assert cam.depth_max == pytest.approx(1.1 * np.percentile(metres, 99), rel=0.02)
        plain = seven_scenes_depth(root / "depths" / f"{frame:08d}.png", register=False, edge_margin=0)
        np.testing.assert_allclose(plain[plain > 0], raw[plain > 0] / 1000.0, rtol=1e-6)
        assert np.all(plain[raw == 0] == 0)  # holes stay unknown
        d = seven_scenes_depth(root / "depths" / f"{frame:08d}.png", cam)
        lo, _, hi = base_depth_range(cam)
        valid = d[d > 0]
        assert lo <= valid.min() and valid.max() <= hi
        assert 0.5 < (d > 0).mean() < (raw > 0).mean()  # cleaning removes some, keeps most
        # No kept pixel sits next to a hole or a depth jump of the registered depth.
        colour_k = seven_scenes_colour_cam(cam).intrinsic
        reg = np.pad(register_depth_to_colour(raw / 1000.0, cam.intrinsic, colour_k), 1)
        kept = d > 0
        for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            nb = reg[1 + dy : 481 + dy, 1 + dx : 641 + dx][kept]
            assert np.all(nb > 0)
            assert np.all(np.abs(d[kept] - nb) <= 0.03 * np.minimum(d[kept], nb) + 1e-3)


def test_registration_of_a_plane() -> None:
    """A fronto-parallel plane keeps its depth; the colour camera's wider view sees past the depth's edge."""
    k = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
    kc = k.copy()
    kc[0, 0] = kc[1, 1] = SEVEN_SCENES_COLOUR_F
    out = register_depth_to_colour(np.full((480, 640), 2.0, np.float32), k, kc)
    inside = out > 0
    assert np.all(out[inside] == 2.0)
    # colour pixel u sees depth pixel 320 + 585 * ((u - 320) / 525 - bx / Z)
    bx = SEVEN_SCENES_COLOUR_BASELINE[0]
    ud = 320 + 585 * ((np.arange(640) - 320) / SEVEN_SCENES_COLOUR_F - bx / 2.0)
    expect = (np.rint(ud) >= 0) & (np.rint(ud) <= 639)
    np.testing.assert_array_equal(inside[240], expect)
    assert not inside[0].any() and not inside[:, 0].any()  # outside the depth camera's view


def _photometric_error(root: Path, ref: int, src: int, colour: bool) -> float:
    """Mean absolute grey difference between the reference and the source resampled through the ref's
    ground-truth depth, with the colour cameras (``colour``) or the cam files' depth cameras."""
    cr, cs = (read_cam(root / "cams" / f"{v:08d}_cam.txt") for v in (ref, src))
    depth = seven_scenes_depth(root / "depths" / f"{ref:08d}.png", cr, register=colour)
    if colour:
        cr, cs = seven_scenes_colour_cam(cr), seven_scenes_colour_cam(cs)
    gray = [
        cv2.imread(str(root / "images" / f"{v:08d}.jpg"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
        for v in (ref, src)
    ]
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    pc = np.linalg.inv(cr.intrinsic) @ np.stack([u * z, v * z, z])
    world = np.linalg.inv(cr.extrinsic) @ np.vstack([pc, np.ones_like(z)])
    ps = cs.intrinsic @ (cs.extrinsic @ world)[:3]
    us, vs = ps[0] / ps[2], ps[1] / ps[2]
    ok = (us >= 0) & (us <= 639) & (vs >= 0) & (vs <= 479)
    x, y = us[ok], vs[ok]
    x0, y0 = np.minimum(x.astype(int), 638), np.minimum(y.astype(int), 478)
    fx, fy = x - x0, y - y0
    g = gray[1]
    sampled = (
        g[y0, x0] * (1 - fx) * (1 - fy)
        + g[y0, x0 + 1] * fx * (1 - fy)
        + g[y0 + 1, x0] * (1 - fx) * fy
        + g[y0 + 1, x0 + 1] * fx * fy
    )
    return float(np.mean(np.abs(sampled - gray[0][v[ok], u[ok]])))


def test_cameras_make_the_views_agree(root: Path) -> None:
    """Through the loader's colour cameras and registered depth a source view matches its reference
    photometrically, clearly better than through the cam files' depth cameras."""
    ref, srcs = read_pair(root / "pair.txt")[30]
    src = srcs[0][0]
    colour = _photometric_error(root, ref, src, colour=True)
    depth_cam = _photometric_error(root, ref, src, colour=False)
    assert colour < 0.85 * depth_cam, (colour, depth_cam)
    assert colour < 12.0


def test_dataset_samples_and_split(root: Path) -> None:
    ds = SevenScenesDataset(root, num_views=3, frames=FRAMES, crop=(128, 128))
    assert len(ds) > 30 and ds.scene == "seven_scenes"
    s = ds[3]
    imgs, gt = s["imgs"], s["depth_gt"]
    assert isinstance(imgs, torch.Tensor) and imgs.shape == (3, 3, 128, 128)
    assert isinstance(gt, torch.Tensor) and gt.shape == (128, 128)
    assert torch.equal(s["mask"], gt > 0) and 0.3 < float((gt > 0).float().mean()) <= 1.0  # type: ignore[arg-type]
    views = s["view_ids"].tolist()  # type: ignore[union-attr]
    assert all(v in FRAMES for v in views)
    ref = views[0]
    cam = read_cam(root / "cams" / f"{ref:08d}_cam.txt")
    k = s["intrinsics"][0].double().numpy()  # type: ignore[index]
    # colour K at half resolution (320x240), then centre-cropped to 128x128
    np.testing.assert_allclose(np.diag(k)[:2], [SEVEN_SCENES_COLOUR_F / 2] * 2, rtol=1e-6)
    np.testing.assert_allclose(k[:2, 2], [160 - 96, 120 - 56], rtol=1e-6)
    e = s["extrinsics"][0].double().numpy()  # type: ignore[index]
    np.testing.assert_allclose(e[:3, :3], cam.extrinsic[:3, :3], atol=1e-6)
    np.testing.assert_allclose(e[:3, 3], cam.extrinsic[:3, 3] + SEVEN_SCENES_COLOUR_BASELINE, atol=1e-6)
    assert s["depth_min"] == pytest.approx(cam.depth_min)
    valid = gt[gt > 0]
    assert s["depth_min"] <= float(valid.min()) and float(valid.max()) <= s["depth_max"]  # type: ignore[operator]

    # training and validation blocks: disjoint, with a gap, and no sources across
    assert max(SEVEN_SCENES_TRAIN) + 1 < min(SEVEN_SCENES_VAL)
    train = SevenScenesDataset(root, num_views=3)
    val = SevenScenesDataset(root, num_views=3, frames=SEVEN_SCENES_VAL)
    assert all(x.ref in SEVEN_SCENES_TRAIN and set(x.srcs) <= set(SEVEN_SCENES_TRAIN) for x in train.samples)
    assert all(x.ref in SEVEN_SCENES_VAL and set(x.srcs) <= set(SEVEN_SCENES_VAL) for x in val.samples)
    assert len(train) > 300 and len(val) > 90


def test_evaluation_scene_stays_in_the_block(root: Path, tmp_path: Path) -> None:
    refs = seven_scenes_val_scene(root, tmp_path / "val", stride=5)
    assert len(refs) == 20 and all(f in SEVEN_SCENES_VAL for _, f in refs)
    pairs = read_pair(tmp_path / "val" / "pair.txt")
    assert all(0 <= s < len(SEVEN_SCENES_VAL) for _, srcs in pairs for s, _ in srcs)
    v, f = refs[1]
    cam = read_cam(tmp_path / "val" / "cams" / f"{v:08d}_cam.txt")
    assert cam.intrinsic[0, 0] == SEVEN_SCENES_COLOUR_F
    assert (tmp_path / "val" / "images" / f"{v:08d}.jpg").resolve() == (
        root / "images" / f"{f:08d}.jpg"
    ).resolve()


def test_training_on_seven_scenes_lowers_the_loss(root: Path, tmp_path: Path) -> None:
    synth = tmp_path / "synth"
    generate(synth, scenes=1, seed=3, size=(128, 128), views=4, workers=1, ss=1)
    cfg = TrainConfig(
        data=str(synth),
        out=str(tmp_path / "run"),
        steps=12,
        crop=(128, 128),
        batch_size=1,
        ckpt_every=6,
        val_every=0,
        val_scenes=0,
        seed=5,
        lr=2e-3,
        seven_scenes=str(root),
        real_fraction=1.0,
        real_val_samples=0,
    )
    torch.manual_seed(0)
    trainer = Trainer(cfg)
    batch = trainer.sample_for(0)
    again = trainer.sample_for(0)
    assert torch.equal(batch["imgs"], again["imgs"])  # sampling is a pure function of (seed, step)
    assert batch["depth_max"][0] < 6.0  # metres: a 7-Scenes sample, not a synthetic one

    def loss() -> float:
        trainer.model.train()
        with torch.no_grad():
            res, gt = forward_batch(trainer.model, batch, trainer.cfg, 1.0, training=True)
            return float(cascade_loss(res, gt, torch.tensor(batch["depth_interval"])).total)

    before = loss()
    trainer.sample_for = lambda step: batch  # type: ignore[method-assign]
    trainer.run(progress=False)
    after = loss()
    assert after < 0.8 * before, (before, after)
