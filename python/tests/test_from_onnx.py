"""Recovering a trainable checkpoint from the shipped export (``models/``): the recovered network computes
what the graphs compute (run by onnxruntime), before and after its batch norms are calibrated."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from cdsmvs.export import CHANNELS, NDEPTHS, FeatureGraph, RefineGraph, RegGraph, VisGraph
from cdsmvs.from_onnx import calibrate_batchnorm, recover_state_dict
from cdsmvs.model import CDSMVSNet
from cdsmvs.onnx_runner import GraphSet
from cdsmvs.pipeline import run_cascade

MODELS = Path(__file__).resolve().parents[2] / "models"


def _cases(model: CDSMVSNet) -> list[tuple[str, torch.nn.Module, dict[str, torch.Tensor]]]:
    gen = torch.Generator().manual_seed(0)
    h, w = 64, 80
    cases: list[tuple[str, torch.nn.Module, dict[str, torch.Tensor]]] = [
        (
            "feature",
            FeatureGraph(model, 0.01),
            {
                "image": torch.rand(2, 3, h, w, generator=gen),
                "epipole": torch.tensor([[-500.0, 300.0, 1.0], [0.6, 0.8, 0.0]]),
            },
        ),
        (
            "refine",
            RefineGraph(model),
            {
                "image": torch.rand(1, 3, 2 * h, 2 * w, generator=gen),
                "depth": torch.rand(1, h, w, generator=gen) * 100 + 500,
                "depth_range": torch.tensor([[425.0, 931.0, 2.65]]),
            },
        ),
    ]
    for s in range(3):
        c, d = CHANNELS[s], NDEPTHS[s]
        cases.append(
            (
                f"stage{s + 1}_vis",
                VisGraph(model, s),
                {
                    "entropy": torch.rand(3, 1, 16, 24, generator=gen) * 3,
                    "ref_curvature": torch.rand(3, 1, 16, 24, generator=gen),
                },
            )
        )
        hyp = torch.linspace(400, 900, d).view(1, d, 1, 1).expand(1, d, 16, 24).contiguous()
        cases.append(
            (
                f"stage{s + 1}_reg",
                RegGraph(model, s),
                {
                    "volume": torch.randn(1, c, d, 16, 24, generator=gen),
                    "vis_sum": torch.rand(1, 1, 16, 24, generator=gen) + 0.5,
                    "hypotheses": hyp,
                },
            )
        )
    return cases


def _check_against_graphs(model: CDSMVSNet, graphs: GraphSet) -> None:
    model.eval()
    for key, module, inputs in _cases(model):
        with torch.no_grad():
            got = module(*inputs.values())
        got = got if isinstance(got, tuple | list) else (got,)
        want = graphs.run(key, **{k: v.numpy() for k, v in inputs.items()})
        for g, x in zip(got, want, strict=True):
            scale = max(1.0, float(np.abs(x).max()))
            np.testing.assert_allclose(g.numpy(), x, rtol=1e-3, atol=2e-4 * scale, err_msg=key)


def test_recovered_model_computes_what_the_graphs_do() -> None:
    if not (MODELS / "manifest.json").is_file():
        pytest.fail(f"{MODELS}: the shipped models are missing")
    sd, folded = recover_state_dict(MODELS)
    model = CDSMVSNet()
    model.load_state_dict(sd, strict=True)
    assert len(folded) == 43  # every batch norm that follows a convolution was folded into it
    graphs = GraphSet(MODELS, threads=1)
    _check_against_graphs(model, graphs)

    # Calibration gives the folded norms their measured statistics and keeps what the model computes.
    k = np.array([[60.0, 0, 32], [0, 60.0, 32], [0, 0, 1]])
    es = np.stack([np.eye(4)] * 3)
    es[1, 0, 3], es[2, 1, 3] = -0.1, 0.08
    imgs = torch.rand(3, 3, 64, 64, generator=torch.Generator().manual_seed(1))

    def run(m: CDSMVSNet, batch: int) -> None:
        run_cascade(m, imgs, np.stack([k] * 3), es, 1.0, 3.0, 2.0 / 192)

    calibrate_batchnorm(model, folded, [0], run)
    bn = dict(model.named_modules())[folded[0].rstrip(".")]
    assert isinstance(bn, torch.nn.BatchNorm2d | torch.nn.BatchNorm3d)
    assert not torch.allclose(bn.running_var, torch.ones_like(bn.running_var))
    _check_against_graphs(model, graphs)
