"""Self-supervised losses: the warp, the reprojection error's minimum at the true depth, smoothness, the
unlabelled loader on DTU scan 24 and a short self-supervised training run that lowers the error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import require_shared

from cdsmvs.data import UnlabelledSceneDataset
from cdsmvs.photometric import photometric_loss, reprojection_error, smoothness, warp_to_reference
from cdsmvs.synth import generate
from cdsmvs.train import TrainConfig, Trainer, forward_batch

F = 100.0
H, W = 64, 96


def texture(seed: int, h: int = H, w: int = W + 40) -> torch.Tensor:
    """A smooth random RGB texture ``[3, h, w]`` in [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 3, h // 4, w // 4, generator=g)
    return torch.nn.functional.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=True)[0]


def plane_pair(depth: float, baseline: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A fronto-parallel textured plane seen by two cameras ``baseline`` apart along x: images
    ``[1,2,3,H,W]``, intrinsics ``[1,2,3,3]``, extrinsics ``[1,2,4,4]``. The source camera sits at
    ``+baseline``, so a plane point at reference column ``x`` appears at ``x - F * baseline / depth``."""
    shift = F * baseline / depth
    assert float(shift).is_integer()
    tex = texture(0)
    ref = tex[:, :, 20 : 20 + W]
    src = tex[:, :, 20 + int(shift) : 20 + int(shift) + W]
    k = torch.tensor([[F, 0.0, W / 2], [0.0, F, H / 2], [0.0, 0.0, 1.0]])
    e_ref = torch.eye(4)
    e_src = torch.eye(4)
    e_src[0, 3] = -baseline  # world-to-camera: camera centre at +baseline
    imgs = torch.stack([ref, src]).unsqueeze(0)
    return imgs, torch.stack([k, k]).unsqueeze(0), torch.stack([e_ref, e_src]).unsqueeze(0)


def test_the_warp_moves_pixels_by_the_disparity() -> None:
    imgs, ks, es = plane_pair(depth=2.0, baseline=0.1)  # disparity 5 px
    depth = torch.full((1, H, W), 2.0)
    warped, valid = warp_to_reference(imgs[:, 1], depth, ks[:, 0], es[:, 0], ks[:, 1], es[:, 1])
    inside = valid[0, 0] > 0
    assert inside[:, 6:].all() and not inside[:, :4].any()  # the source sees column x - 5
    assert torch.allclose(warped[0][:, inside], imgs[0, 0][:, inside], atol=1e-5)


def test_the_reprojection_error_is_smallest_at_the_true_depth() -> None:
    imgs, ks, es = plane_pair(depth=2.0, baseline=0.2)  # disparity 10 px
    errors = {}
    for z in (1.6, 1.8, 1.9, 2.0, 2.1, 2.2, 2.5):
        err, seen = reprojection_error(imgs, ks, es, torch.full((1, H, W), z))
        errors[z] = float(err[seen].mean())
    assert min(errors, key=errors.__getitem__) == 2.0, errors
    assert errors[2.0] < 0.5 * min(errors[1.9], errors[2.1]), errors  # (borders: SSIM windows)
    # half-resolution depth: the images and intrinsics are resized with it
    err, seen = reprojection_error(imgs, ks, es, torch.full((1, H // 2, W // 2), 2.0))
    assert err.shape == (1, H // 2, W // 2) and float(err[seen].mean()) < 0.02


def test_smoothness_is_zero_for_a_plane_and_grows_with_noise() -> None:
    img = texture(1, H, W).unsqueeze(0)
    flat = torch.full((1, H, W), 3.0)
    noisy = flat + 0.3 * torch.rand(1, H, W, generator=torch.Generator().manual_seed(2))
    assert float(smoothness(flat, img)[0]) == 0.0
    assert float(smoothness(noisy, img)[0]) > 0.01


@pytest.fixture(scope="module")
def dtu() -> Path:
    return require_shared("data", "dtu_scan24")


def test_the_unlabelled_loader_reads_dtu_without_depth(dtu: Path) -> None:
    ds = UnlabelledSceneDataset(dtu, num_views=3, size=(400, 300), crop=(256, 192), random_crop=True)
    assert len(ds) == 49
    s = ds[7]
    assert s["imgs"].shape == (3, 3, 192, 256) and s["labelled"] is False
    assert not bool(s["depth_gt"].any())
    k = s["intrinsics"][0]
    assert k[0, 0] == pytest.approx(2892.33057 * 400 / 1600, rel=1e-4)  # resized with the image
    assert s["depth_min"] == pytest.approx(425.0)  # the cam file's depth line, in millimetres
    sized = UnlabelledSceneDataset(dtu, num_views=2, crop=(128, 128), sizes=[(400, 300), (800, 600)])
    focal = set()
    for epoch in range(6):
        sized.set_epoch(epoch)
        focal.add(round(float(sized[3]["intrinsics"][0][0, 0])))
    assert focal == {round(2892.33057 / 4), round(2892.33057 / 2)}
    with pytest.raises(FileNotFoundError, match="pair.txt"):
        UnlabelledSceneDataset(dtu / "images")


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    generate(out, scenes=1, seed=3, size=(128, 128), views=4, workers=1, ss=1)
    return out


def unlabelled_config(synth: Path, dtu: Path, out: Path, fraction: float) -> TrainConfig:
    """Ten steps of batch 1 at 128x128 with ``fraction`` of the samples from DTU without depth."""
    return TrainConfig(
        data=str(synth),
        out=str(out),
        steps=10,
        views=3,
        crop=(128, 128),
        batch_size=1,
        ckpt_every=10,
        val_every=0,
        val_scenes=0,
        seed=4,
        lr=1e-3,
        unlabelled=(str(dtu),),
        unlabelled_fraction=fraction,
        unlabelled_sizes=((400, 300),),
    )


def test_self_supervised_training_lowers_the_photometric_error(
    dtu: Path, synth: Path, tmp_path: Path
) -> None:
    torch.manual_seed(0)
    trainer = Trainer(unlabelled_config(synth, dtu, tmp_path / "run", 1.0))
    batch = trainer.sample_for(0)
    assert not bool(batch["labelled"].any())

    def error() -> float:
        trainer.model.train()
        with torch.no_grad():
            res, _ = forward_batch(trainer.model, batch, trainer.cfg, 1.0, training=True)
            terms = photometric_loss(
                res, batch["imgs"], batch["intrinsics"], batch["extrinsics"], ~batch["labelled"], 1.0, 0.0
            )
            return float(terms.total)

    before = error()
    trainer.sample_for = lambda step: batch  # type: ignore[method-assign]
    history = trainer.run(progress=False)
    after = error()
    assert all(r["unlabelled"] == 1 and r["photometric"][-1] > 0 for r in history)
    assert np.isfinite(after) and after < 0.9 * before, (before, after)


def test_the_unlabelled_share_must_fit_beside_the_others(dtu: Path, synth: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unlabelled_fraction"):
        Trainer(unlabelled_config(synth, dtu, tmp_path / "run", 1.5))
