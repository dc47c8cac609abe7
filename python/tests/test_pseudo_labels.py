"""Pseudo ground truth: consistent depth is kept, inconsistent depth dropped, and the written scene trains."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from cdsmvs.io import Cam, read_cam, read_pfm, write_pfm
from cdsmvs.pseudo_labels import ConsistencyOptions, consistent_count, main, make_scene, scaled_cam
from cdsmvs.synth import generate
from cdsmvs.train import TrainConfig, Trainer


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    generate(out, scenes=1, seed=5, size=(128, 128), views=5, workers=1, ss=1)
    return next(p for p in out.iterdir() if (p / "pair.txt").is_file())


def engine_like_depths(scene: Path, out: Path) -> Path:
    """The scene's true depth maps, named as ``cdsmvs-run --depth-dir`` names them."""
    out.mkdir(parents=True, exist_ok=True)
    for p in (scene / "depths").glob("*.pfm"):
        shutil.copy(p, out / p.name)
    return out


def test_true_depth_is_kept_and_a_wrong_patch_is_dropped(scene: Path, tmp_path: Path) -> None:
    depths = engine_like_depths(scene, tmp_path / "depths")
    wrong = read_pfm(depths / "00000000.pfm").copy()
    wrong[40:80, 40:80] *= 1.05  # 5 % off: no other view agrees there
    write_pfm(depths / "00000000.pfm", wrong)
    opts = ConsistencyOptions(sources=4, min_consistent=2)
    stats = make_scene(scene, depths, tmp_path / "out", opts)
    label = read_pfm(tmp_path / "out" / "depths" / "00000000.pfm")
    truth = read_pfm(scene / "depths" / "00000000.pfm")
    # the wrong patch is gone (but for a few pixels at depth edges that land on another surface by chance)
    assert (label[42:78, 42:78] > 0).mean() < 0.05
    kept = label > 0
    assert kept.mean() > 0.5, stats  # most of the rest survives
    assert np.array_equal(label[kept], wrong[kept])  # and is the input depth itself
    assert (label[kept] == truth[kept]).mean() > 0.99
    other = read_pfm(tmp_path / "out" / "depths" / "00000002.pfm")
    assert (other > 0).mean() > 0.6  # views that are right keep most pixels
    # images and cameras at the depth maps' size
    cam = read_cam(tmp_path / "out" / "cams" / "00000000_cam.txt")
    assert np.allclose(cam.intrinsic, read_cam(scene / "cams" / "00000000_cam.txt").intrinsic)


def test_the_pseudo_scene_is_training_data(scene: Path, tmp_path: Path) -> None:
    depths = engine_like_depths(scene, tmp_path / "depths")
    assert main(["--scene", str(scene), "--depths", str(depths), "--out", str(tmp_path / "p" / "s")]) == 0
    cfg = TrainConfig(
        data=str(scene.parent),
        out=str(tmp_path / "run"),
        crop=(128, 128),
        batch_size=4,
        val_scenes=0,
        pseudo_data=str(tmp_path / "p"),
        pseudo_fraction=1.0,
    )
    trainer = Trainer(cfg)
    assert trainer.dataset_for(0.99) is trainer.pseudo_set
    batch = trainer.sample_for(0)
    assert bool(batch["labelled"].all()) and float((batch["depth_gt"] > 0).float().mean()) > 0.5


def test_missing_depth_maps_are_named(
    scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    depths = engine_like_depths(scene, tmp_path / "depths")
    (depths / "00000003.pfm").unlink()
    assert main(["--scene", str(scene), "--depths", str(depths), "--out", str(tmp_path / "out")]) == 1
    assert "00000003.pfm" in capsys.readouterr().err
    write_pfm(depths / "00000003.pfm", np.ones((64, 64), dtype=np.float32))
    with pytest.raises(ValueError, match="differ in size"):
        make_scene(scene, depths, tmp_path / "out", ConsistencyOptions())
    with pytest.raises(ValueError, match="min_consistent"):
        ConsistencyOptions(sources=2, min_consistent=3).validate()


def test_each_consistency_bound_drops_a_wrong_depth_on_its_own(scene: Path) -> None:
    truth = read_pfm(scene / "depths" / "00000000.pfm")
    cam = read_cam(scene / "cams" / "00000000_cam.txt")
    others = [
        (read_pfm(scene / "depths" / f"{v:08d}.pfm"), read_cam(scene / "cams" / f"{v:08d}_cam.txt"))
        for v in (1, 2, 3)
    ]
    wrong = truth * np.float32(1.05)
    only_relative = ConsistencyOptions(sources=3, min_consistent=2, max_pixel=1e9, max_relative=0.01)
    only_pixel = ConsistencyOptions(sources=3, min_consistent=2, max_pixel=1.0, max_relative=1e9)
    for opts in (only_relative, only_pixel):
        right = (consistent_count(truth, cam, others, opts) >= opts.min_consistent).mean()
        off = (consistent_count(wrong, cam, others, opts) >= opts.min_consistent).mean()
        assert right > 0.6 and off < 0.1 * right, (opts, right, off)


def test_cameras_scale_row_by_row() -> None:
    k = np.array([[100.0, 0.5, 64.0], [0.0, 90.0, 48.0], [0.0, 0.0, 1.0]])
    cam = scaled_cam(Cam(np.eye(4), k, 1.0, 0.1, 192, 20.0), 0.5, 0.25)
    assert np.allclose(cam.intrinsic, [[50.0, 0.25, 32.0], [0.0, 22.5, 12.0], [0.0, 0.0, 1.0]])
    assert cam.depth_min == 1.0 and cam.depth_max == 20.0
