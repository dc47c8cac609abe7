"""Tests for cdsmvs.synth_photo: photo textures, the room shell, determinism, depth consistent with the
cameras, the command line; and the trainer's photo-scene share."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import require_shared

from cdsmvs.io import load_image, read_cam, read_pair, read_pfm
from cdsmvs.synth import F32
from cdsmvs.synth_photo import KINDS, PhotoLibrary, RoomShell, main, render_photo_scene


@pytest.fixture(scope="module")
def lib() -> PhotoLibrary:
    # a few DTU photographs are enough (sorted, so the same ones every run)
    folder = require_shared("data", "dtu_scan24", "images")
    return PhotoLibrary(paths=sorted(folder.glob("*.jpg"))[:4])


def test_texture_is_seamless_photo_crop(lib: PhotoLibrary) -> None:
    tex = lib.texture(np.random.default_rng(0), 128)
    assert tex.shape == (128, 128, 3) and tex.dtype == np.float32
    assert 0.0 <= float(tex.min()) and float(tex.max()) <= 1.0
    assert float(tex.std()) > 0.02  # a photograph, not a flat colour
    # wrapping across the border continues the image mirrored: no seam
    np.testing.assert_array_equal(tex[:, 0], tex[:, -1])
    np.testing.assert_array_equal(tex[0], tex[-1])
    again = lib.texture(np.random.default_rng(0), 128)
    np.testing.assert_array_equal(tex, again)


def test_room_shell_hits_inside_faces() -> None:
    room = RoomShell(
        texture=np.zeros((4, 4, 3), F32),
        density=1.0,
        centre=np.zeros(3),
        half=np.array([2.0, 3.0, 1.5]),
        rot=np.eye(3),
    )
    o = np.array([0.5, 0.0, 0.0])
    dirs = (
        np.array([[1.0, -1.0, 0.0]], F32),
        np.array([[0.0, 0.0, 1.0]], F32),
        np.array([[0.0, 0.0, 0.0]], F32),
    )
    t = room.intersect(o, dirs)
    np.testing.assert_allclose(t[0], [1.5, 2.5, 3.0], rtol=1e-6)
    p = o + t[0][:, None] * np.stack([d[0] for d in dirs], axis=1)
    n, _, _ = room.surface(p.astype(F32))
    np.testing.assert_allclose(n, [[-1, 0, 0], [1, 0, 0], [0, -1, 0]], atol=1e-6)  # facing the camera
    outside = room.intersect(np.array([5.0, 0.0, 0.0]), (dirs[0] * 0 + 1, dirs[1] * 0, dirs[2] * 0))
    assert np.isinf(outside[0, 0])  # seen from outside it is nothing


@pytest.mark.parametrize("kind", KINDS)
def test_deterministic_and_depth_consistent(lib: PhotoLibrary, kind: str) -> None:
    a = render_photo_scene(5, 2, lib, size=(96, 64), views=3, kinds=[kind], ss=1)
    b = render_photo_scene(5, 2, lib, size=(96, 64), views=3, kinds=[kind], ss=1)
    c = render_photo_scene(5, 3, lib, size=(96, 64), views=3, kinds=[kind], ss=1)
    for x, y in zip(a.images, b.images, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.images[0], c.images[0])
    assert all(im.shape == (64, 96, 3) and im.dtype == np.float32 for im in a.images)
    d0 = a.depths[0]
    assert d0.shape == (64, 96) and (d0 > 0).mean() > 0.3
    lo, hi = a.depth_ranges[0]
    assert lo <= d0[d0 > 0].min() and d0.max() <= hi
    # reference depth reprojected into the best source agrees with that view's own depth where visible
    src = a.pairs[0][1][0][0]
    vv, uu = np.nonzero(d0 > 0)
    x = a.cameras[0].back_project(uu.astype(float), vv.astype(float), d0[vv, uu].astype(float))
    u, v, z = a.cameras[src].project(x)
    ju, iv = np.rint(u).astype(int), np.rint(v).astype(int)
    inside = (z > 0) & (ju >= 0) & (ju < 96) & (iv >= 0) & (iv < 64)
    assert inside.mean() > 0.3
    ds = a.depths[src][iv[inside], ju[inside]]
    agree = np.abs(ds - z[inside]) < 0.02 * z[inside]
    assert agree.mean() > 0.6, agree.mean()


def test_cli_layout_and_errors(tmp_path: Path) -> None:
    folder = require_shared("data", "dtu_scan24", "images")
    out = tmp_path / "photo"
    args = ["--out", str(out), "--scenes", "1", "--seed", "1", "--size", "96x64", "--views", "3"]
    assert main([*args, "--photos", str(folder), "--kinds", "street", "-q"]) == 0
    d = out / "scene_0000"
    assert [r for r, _ in read_pair(d / "pair.txt")] == [0, 1, 2]
    for v in range(3):
        assert load_image(d / "images" / f"{v:08d}.jpg").shape == (64, 96, 3)
        assert read_pfm(d / "depths" / f"{v:08d}.pfm").shape == (64, 96)
        assert read_cam(d / "cams" / f"{v:08d}_cam.txt").num_depth == 192
    assert json.loads((d / "synthetic.json").read_text())["generator"] == "cdsmvs.synth_photo"
    assert main([*args, "--photos", str(tmp_path / "missing"), "-q"]) == 2
    assert main([*args, "--photos", str(folder), "--kinds", "moon", "-q"]) == 2
    assert main([*args, "-q"]) == 2  # no photographs at all


def test_trainer_draws_photo_share(lib: PhotoLibrary, tmp_path: Path) -> None:
    from cdsmvs.synth import generate
    from cdsmvs.synth_photo import generate as generate_photo
    from cdsmvs.train import TrainConfig, Trainer

    generate(tmp_path / "synth", scenes=1, seed=3, size=(128, 128), views=3, workers=1, ss=1)
    generate_photo(tmp_path / "photo", 1, lib, seed=2, size=(128, 128), views=3, kinds=["objects"])
    cfg = TrainConfig(
        data=str(tmp_path / "synth"),
        out=str(tmp_path / "run"),
        steps=1,
        crop=(128, 128),
        batch_size=1,
        val_every=0,
        val_scenes=0,
        photo_data=str(tmp_path / "photo"),
        photo_fraction=0.4,
        keep_every=1,
    )
    trainer = Trainer(cfg)
    assert trainer.dataset_for(0.1) is trainer.photo_set
    assert trainer.dataset_for(0.5) is trainer.train_set
    trainer.run(progress=False)
    assert (tmp_path / "run" / "step1.ckpt").is_file()
    with pytest.raises(ValueError, match="photo_fraction"):
        Trainer(TrainConfig(**{**cfg.__dict__, "photo_fraction": 1.5}))
