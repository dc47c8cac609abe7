"""The device path's graphs (``stageN_volume``, ``stageN_regularise``) through onnxruntime against
the model's own warping, pair aggregation, 3D U-Net and depth/confidence."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
import pytest
import torch
from conftest import OFFICIAL

from cdsmvs.checkpoint import load_model
from cdsmvs.export.device_graphs import stage_reference
from cdsmvs.export.format import CHANNELS
from cdsmvs.export.writer import _export_device_graphs
from cdsmvs.model import CDSMVSNet, depth_and_confidence


@pytest.fixture(scope="module")
def device_graphs(tmp_path_factory: pytest.TempPathFactory) -> tuple[CDSMVSNet, Path]:
    torch.manual_seed(0)
    model = load_model(OFFICIAL) if OFFICIAL.is_file() else CDSMVSNet().eval()
    out = tmp_path_factory.mktemp("device_graphs")
    graphs: dict[str, Any] = {}
    _export_device_graphs(model, out, lambda key, file: graphs.setdefault(key, file))
    assert sorted(graphs) == sorted(f"stage{s}_{p}" for s in (1, 2, 3) for p in ("volume", "regularise"))
    return model, out


def _session(path: Path) -> ort.InferenceSession:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def _projections(p: int, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A reference ``K [I | 0]`` and ``p`` sources turned and shifted so that part of each warp
    falls outside the source."""
    k = torch.tensor([[0.9 * w, 0.0, w / 2.0], [0.0, 0.9 * w, h / 2.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    ref = torch.eye(4, dtype=torch.float64)
    ref[:3, :3] = k
    srcs = []
    for i in range(p):
        a = 0.05 * (i + 1)
        rot = torch.tensor(
            [[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]],
            dtype=torch.float64,
        )
        e = torch.eye(4, dtype=torch.float64)
        e[:3, :3] = rot
        e[:3, 3] = torch.tensor([-300.0 - 100.0 * i, 10.0, 5.0], dtype=torch.float64)
        pm = torch.eye(4, dtype=torch.float64)
        pm[:3, :4] = k @ e[:3, :4]
        srcs.append(pm)
    return torch.stack(srcs), ref.expand(p, 4, 4)


@pytest.mark.parametrize("stage", [0, 1, 2])
def test_volume_graph_matches_model_warp_and_aggregation(
    device_graphs: tuple[CDSMVSNet, Path], stage: int
) -> None:
    model, out = device_graphs
    g = torch.Generator().manual_seed(stage)
    p, c, h, w, d = 3, CHANNELS[stage], 20, 28, 12  # other sizes and D than the export traced
    ref_f = torch.tanh(torch.randn(p, c, h, w, generator=g))
    src_f = torch.tanh(torch.randn(p, c, h, w, generator=g))
    curv = torch.rand(p, 1, h, w, generator=g)
    hyp = 450.0 + 400.0 * torch.rand(d, h, w, generator=g)
    src_proj, ref_proj = _projections(p, h, w)
    with torch.no_grad():
        want = stage_reference(model, stage, ref_f, curv, src_f, src_proj.float(), ref_proj.float(), hyp)
    warp = (src_proj @ torch.inverse(ref_proj))[:, :3, :].float()
    (got,) = _session(out / f"stage{stage + 1}_volume.onnx").run(
        None,
        {
            "ref_feature": ref_f.numpy(),
            "ref_curvature": curv.numpy(),
            "src_feature": src_f.numpy(),
            "warp": warp.numpy(),
            "hypotheses": hyp.numpy(),
        },
    )
    assert got.shape == (1, c, d, h, w)
    want_np = want.numpy()
    # Some samples must fall outside the sources (the zero rule is exercised).
    assert (np.abs(want_np) < 1e-12).mean() > 0.01
    err = np.abs(got - want_np).max() / np.abs(want_np).max()
    assert err < 1e-4, err


@pytest.mark.parametrize("stage", [0, 1, 2])
def test_regularise_graph_matches_model(device_graphs: tuple[CDSMVSNet, Path], stage: int) -> None:
    model, out = device_graphs
    g = torch.Generator().manual_seed(10 + stage)
    c, d, h, w = CHANNELS[stage], 16, 24, 32  # other sizes than traced
    cost = torch.randn(1, c, d, h, w, generator=g)
    hyp = torch.sort(450.0 + 400.0 * torch.rand(d, h, w, generator=g), dim=0).values
    with torch.no_grad():
        logits = model.cost_regularization[stage](cost)
        want_depth, want_conf, _ = depth_and_confidence(logits, hyp.unsqueeze(0))
    depth, conf = _session(out / f"stage{stage + 1}_regularise.onnx").run(
        None, {"cost": cost.numpy(), "hypotheses": hyp.numpy()}
    )
    assert depth.shape == (1, h, w) and conf.shape == (1, h, w)
    np.testing.assert_allclose(depth, want_depth.numpy(), rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(conf, want_conf.numpy(), atol=1e-4)
