"""The PyTorch network against the published checkpoints and golden fixtures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import require_shared

from cdsmvs.checkpoint import CheckpointError, load_model, read_state_dict, save_checkpoint
from cdsmvs.geometry import epipoles
from cdsmvs.model import CDSMVSNet, count_parameters, direction_field
from cdsmvs.pipeline import run_cascade

CHECKPOINTS = [
    "both_dtu_blended/cds_mvsnet.ckpt",
    "dtu_only/checkpoint-epoch24.pth",
    "fine_tuning_on_blended/cds_mvsnet.ckpt",
]


def within(a: np.ndarray, b: np.ndarray, scale: float, p99: float, p999: float) -> None:
    err = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)) / scale
    assert np.percentile(err, 99) <= p99, f"99th percentile {np.percentile(err, 99):.4g} > {p99}"
    assert np.percentile(err, 99.9) <= p999, f"99.9th percentile {np.percentile(err, 99.9):.4g} > {p999}"


@pytest.mark.parametrize("name", CHECKPOINTS)
def test_published_checkpoints_load_strictly(name: str) -> None:
    path = require_shared("weights", "official", *name.split("/"))
    sd = read_state_dict(path)
    assert len(sd) == 387
    model = load_model(path)
    assert count_parameters(model) == 981_622


def test_parameter_count_of_fresh_model() -> None:
    assert count_parameters(CDSMVSNet()) == 981_622


def run_fixture(path: Path, keep_features: bool):  # noqa: ANN201
    f = np.load(path)
    model = load_model(require_shared("weights", "official", "both_dtu_blended", "cds_mvsnet.ckpt"))
    dv = f["depth_values"]
    iv = float(dv[1] - dv[0])
    with torch.no_grad():
        res = run_cascade(
            model,
            torch.from_numpy(f["images"]),
            f["intrinsics"].astype(np.float64),
            f["extrinsics"].astype(np.float64),
            float(dv[0]),
            float(dv[-1]),
            iv,
            keep_features=keep_features,
        )
    return f, res, iv


def test_fixture_320x256_every_tensor() -> None:
    f, res, iv = run_fixture(
        require_shared("fixtures", "official", "dtu_scan24_ref0_320x256_v3.npz"), keep_features=True
    )
    assert np.array_equal(f["half_res_ref_image"], f["images"][0][:, ::2, ::2])
    for i in range(2):
        ref_e, src_e = res.epipoles[i]
        assert ref_e[2] == 1.0 and src_e[2] == 1.0
        np.testing.assert_allclose(ref_e[:2], f[f"pair{i + 1}_ref_epipole"], rtol=1e-4)
        np.testing.assert_allclose(src_e[:2], f[f"pair{i + 1}_src_epipole"], rtol=1e-4)
    feats = res.features[0]
    for s in range(3):
        for ours, key in [
            (feats["ref"][s], f"pair1_ref_stage{s + 1}_feature"),
            (feats["src"][s], f"pair1_src_stage{s + 1}_feature"),
            (feats["ref_curvature"][s], f"pair1_ref_stage{s + 1}_curvature"),
        ]:
            err = np.abs(ours.numpy() - f[key])
            assert np.percentile(err, 99.9) <= 1e-4, key
            assert err.max() <= 1e-2, key
    hyp1 = res.stages[0].hypotheses[0].numpy()
    assert np.abs(hyp1 - f["stage1_depth_samples"]).max() / iv <= 1e-4
    for s in (1, 2):
        within(res.stages[s].hypotheses[0].numpy(), f[f"stage{s + 1}_depth_samples"], iv, 0.01, 0.05)
    for s in range(3):
        st = res.stages[s]
        within(st.depth[0].numpy(), f[f"stage{s + 1}_depth"], iv, 0.01, 0.05)
        err = np.abs(st.confidence[0].numpy() - f[f"stage{s + 1}_confidence"])
        assert np.percentile(err, 99.9) <= 5e-3
    assert res.refined is not None
    within(res.refined[0].numpy(), f["depth"], iv, 0.01, 0.05)


@pytest.mark.parametrize("name", ["dtu_scan24_ref0_640x512_v5.npz", "dtu_scan24_ref30_640x512_v5.npz"])
def test_fixture_640x512(name: str) -> None:
    f, res, iv = run_fixture(require_shared("fixtures", "official", name), keep_features=False)
    assert res.refined is not None
    within(res.refined[0].numpy(), f["depth"], iv, 0.01, 0.05)
    for s in range(3):
        err = np.abs(res.stages[s].confidence[0].numpy() - f[f"stage{s + 1}_confidence"])
        assert np.percentile(err, 99.9) <= 5e-3


def test_epipole_at_infinity_gives_parallel_field() -> None:
    k = np.array([[500.0, 0, 320], [0, 500.0, 256], [0, 0, 1]])
    e_ref = np.eye(4)
    e_src = np.eye(4)
    e_src[0, 3] = -0.3  # pure sideways translation: epipoles at infinity
    ref_epi, src_epi = epipoles(k, e_ref, k, e_src)
    assert ref_epi[2] == 0.0 and src_epi[2] == 0.0
    np.testing.assert_allclose(np.abs(ref_epi[:2]), [1.0, 0.0], atol=1e-12)
    field = direction_field(torch.from_numpy(ref_epi[None]).float(), 8, 10, 1)
    # constant and unit length everywhere
    assert torch.allclose(field, field[:, :, :1, :1].expand_as(field))
    assert torch.allclose(field.norm(dim=1), torch.ones(1, 8, 10), atol=1e-5)
    # the whole network runs and stays finite on such a pair
    model = CDSMVSNet().eval()
    imgs = torch.rand(2, 3, 128, 128)
    ext = np.stack([e_ref, e_src])
    ks = np.stack([k * [[128 / 640], [128 / 512], [1]]] * 2)
    with torch.no_grad():
        res = run_cascade(model, imgs, ks, ext, 1.0, 5.0, 4.0 / 191)
    assert res.refined is not None and torch.isfinite(res.refined).all()


def test_nearly_infinite_epipole_is_finite_and_consistent() -> None:
    k = np.array([[500.0, 0, 320], [0, 500.0, 256], [0, 0, 1]])
    e_src = np.eye(4)
    e_src[:3, 3] = [-0.3, 0.0, 1e-5]
    ref_epi, _ = epipoles(k, np.eye(4), k, e_src)
    assert ref_epi[2] == 1.0 and abs(ref_epi[0]) > 1e5


def test_bad_checkpoints_give_clear_errors(tmp_path: Path) -> None:
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a torch checkpoint"):
        load_model(junk)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_model(tmp_path / "missing.ckpt")
    wrong = tmp_path / "wrong.ckpt"
    torch.save({"state_dict": {"feature.conv00.conv.convs.0.weight": torch.zeros(1)}}, wrong)
    with pytest.raises(CheckpointError, match="do not match"):
        load_model(wrong)


def test_own_checkpoint_round_trip(tmp_path: Path) -> None:
    model = CDSMVSNet()
    path = tmp_path / "ours.ckpt"
    save_checkpoint(path, model, step=3)
    loaded = load_model(path)
    for (ka, va), (kb, vb) in zip(model.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb)
