"""Every exported graph, run through onnxruntime, agrees with the PyTorch module it came from."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import OFFICIAL

from cdsmvs.checkpoint import load_model
from cdsmvs.export import FeatureGraph, PairGraph, RefineGraph, RegGraph, export_all
from cdsmvs.model import CDSMVSNet
from cdsmvs.onnx_runner import GraphSet


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[CDSMVSNet, Path]:
    torch.manual_seed(0)
    model = load_model(OFFICIAL) if OFFICIAL.is_file() else CDSMVSNet().eval()
    out = tmp_path_factory.mktemp("graphs")
    export_all(model, out, checkpoint=OFFICIAL.name)
    return model, out


def test_manifest_describes_graphs(exported: tuple[CDSMVSNet, Path]) -> None:
    _, out = exported
    m = json.loads((out / "manifest.json").read_text())
    assert m["ndepths"] == [48, 32, 8] and m["interval_ratios"] == [4.0, 1.5, 0.75]
    assert m["temperature"] == 0.01 and m["channels"] == [32, 16, 8]
    expected = {"feature", "refine"} | {f"stage{s}_{k}" for s in (1, 2, 3) for k in ("pair", "reg")}
    assert set(m["graphs"]) == expected
    for g in m["graphs"].values():
        assert hashlib.sha256((out / g["file"]).read_bytes()).hexdigest() == g["sha256"]
    feat = m["graphs"]["feature"]
    assert [i["name"] for i in feat["inputs"]] == ["image", "epipole"]
    assert feat["inputs"][0]["shape"] == ["N", 3, "H", "W"]


def frac_close(a: np.ndarray, b: np.ndarray, tol: float) -> float:
    return float((np.abs(a - b) <= tol).mean())


@pytest.mark.parametrize("size", [(128, 192), (192, 256)])
def test_graphs_match_pytorch(exported: tuple[CDSMVSNet, Path], size: tuple[int, int]) -> None:
    model, out = exported
    g = GraphSet(out, threads=2)
    torch.manual_seed(1)
    h, w = size
    with torch.no_grad():
        img = torch.rand(2, 3, h, w)
        epi = torch.tensor([[-1357.0, 2425.0, 1.0], [0.6, 0.8, 0.0]])
        ours = FeatureGraph(model, 0.01)(img, epi)
        theirs = g.run("feature", image=img.numpy(), epipole=epi.numpy())
        for a, b in zip(ours, theirs, strict=True):
            assert a.shape == b.shape
            assert frac_close(a.numpy(), b, 1e-4) >= 0.999
        for s, (c, d) in enumerate(zip((32, 16, 8), (48, 32, 8), strict=True)):
            hs, ws = h // 2 ** (3 - s), w // 2 ** (3 - s)
            rf = torch.tanh(torch.randn(1, c, hs, ws))
            wp = torch.tanh(torch.randn(1, c, d, hs, ws))
            cv = torch.rand(1, 1, hs, ws)
            a = PairGraph(model, s)(rf, wp, cv)
            b = g.run(
                f"stage{s + 1}_pair", ref_feature=rf.numpy(), warped=wp.numpy(), ref_curvature=cv.numpy()
            )
            for x, y in zip(a, b, strict=True):
                assert frac_close(x.numpy(), y, 1e-4) >= 0.999
            iv = 2.65
            hyp = (425 + iv * 4 * torch.arange(d, dtype=torch.float32)).view(1, d, 1, 1).expand(1, d, hs, ws)
            hyp = hyp.contiguous()
            vol = torch.randn(1, c, d, hs, ws) * 0.3
            vs = torch.rand(1, 1, hs, ws) + 1
            dep, conf, prob = RegGraph(model, s)(vol, vs, hyp)
            od, oc, op = g.run(
                f"stage{s + 1}_reg", volume=vol.numpy(), vis_sum=vs.numpy(), hypotheses=hyp.numpy()
            )
            err = np.abs(dep.numpy() - od) / iv
            assert np.percentile(err, 99) <= 0.01 and np.percentile(err, 99.9) <= 0.05
            assert np.percentile(np.abs(conf.numpy() - oc), 99.9) <= 5e-3
            assert frac_close(prob.numpy(), op, 1e-4) >= 0.999
        im = torch.rand(1, 3, h, w)
        dp = torch.rand(1, h // 2, w // 2) * 300 + 500
        dr = torch.tensor([[425.0, 931.15, 2.65]])
        a = RefineGraph(model)(im, dp, dr).numpy()
        (b,) = g.run("refine", image=im.numpy(), depth=dp.numpy(), depth_range=dr.numpy())
        err = np.abs(a - b) / 2.65
        assert np.percentile(err, 99) <= 0.01 and np.percentile(err, 99.9) <= 0.05
