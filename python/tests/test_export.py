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
from cdsmvs.export import (
    Conv0Graph,
    CostRestGraph,
    FastDynamicConv,
    FeatureGraph,
    FeatureStemGraph,
    FeatureTailGraph,
    RefineGraph,
    RefineResGraph,
    VisGraph,
    cost_head,
    export_all,
    kernel_weights,
    refine_from_res,
)
from cdsmvs.model import CDSMVSNet, depth_and_confidence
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
    expected = {"refine_res", "feature_stem", "feature_tail", "kernel_weights"} | {
        f"stage{s}_{k}" for s in (1, 2, 3) for k in ("vis", "conv0", "cost_rest")
    }
    # The device path's graphs are listed as optional ones.
    device = {f"stage{s}_{k}" for s in (1, 2, 3) for k in ("volume", "regularise")}
    assert set(m["device_graphs"]) == device and m["version"] == 5
    assert set(m["graphs"]) == expected | device
    # Only the graphs the manifest lists: the per-pair graphs of manifest version 3 are gone.
    assert {p.name for p in out.glob("*.onnx")} == {g["file"] for g in m["graphs"].values()}
    for g in m["graphs"].values():
        assert hashlib.sha256((out / g["file"]).read_bytes()).hexdigest() == g["sha256"]
    tail = m["graphs"]["feature_tail"]
    assert [i["name"] for i in tail["inputs"]] == ["branch0", "branch1", "branch2", "epipole"]
    assert m["graphs"]["feature_stem"]["inputs"][0]["shape"] == ["N", 3, "H", "W"]


def frac_close(a: np.ndarray, b: np.ndarray, tol: float) -> float:
    return float((np.abs(a - b) <= tol).mean())


def _pairs_batch(h: int, w: int, p: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A reference, ``p`` sources and their epipoles (reference's per pair, then the sources')."""
    ref = torch.rand(1, 3, h, w)
    src = torch.rand(p, 3, h, w)
    epi = torch.randn(2 * p, 3) * 800
    epi[:, 2] = 1.0
    epi[1] = torch.tensor([0.6, 0.8, 0.0])  # an epipole at infinity
    return ref, src, epi


def test_fused_graph_variants_match_the_model_in_pytorch(exported: tuple[CDSMVSNet, Path]) -> None:
    """The export-only rearrangements (merged convolutions, written-out softmax, two-level
    instance norm, shared reference stem) compute the model's maths."""
    model, _ = exported
    torch.manual_seed(2)
    p, h, w = 3, 64, 96
    with torch.no_grad():
        ref, src, epi = _pairs_batch(h, w, p)
        want = FeatureGraph(model, 0.01)(torch.cat([ref.expand(p, -1, -1, -1), src]), epi)
        stem, tail = FeatureStemGraph(model, 0.01), FeatureTailGraph(model, 0.01)
        got_ref = tail(*stem(ref), epi[:p])
        got_src = tail(*stem(src), epi[p:])
        for i, (a, r, s) in enumerate(zip(want, got_ref, got_src, strict=True)):
            b = torch.cat([r, s])
            assert a.shape == b.shape, (i, a.shape, b.shape)
            assert frac_close(a.numpy(), b.numpy(), 1e-4) >= 0.999, i
        for s, c in enumerate((32, 16, 8)):
            rf = torch.tanh(torch.randn(2, c, 8, 12))
            wp = torch.tanh(torch.randn(2, c, 8, 8, 12))
            cv = torch.rand(2, 1, 8, 12)
            _, vis, sim = model.stage_net.pair(s, rf, wp, cv)
            logp = torch.log_softmax(sim, dim=1)
            entropy = -(logp.exp() * logp).sum(dim=1, keepdim=True)
            assert torch.allclose(VisGraph(model, s)(entropy, cv), vis, atol=1e-6)
            vol = torch.randn(1, c, 8, 8, 16)
            zero = torch.zeros(1, c, 1, 8, 16)
            # conv0 in two slabs of four hypotheses, each with its neighbours (zeros past the ends)
            slabs = [torch.cat([zero, vol[:, :, :5]], 2), torch.cat([vol[:, :, 3:], zero], 2)]
            skip = torch.cat([Conv0Graph(model, s)(x) for x in slabs], 2)
            assert torch.allclose(skip, model.cost_regularization[s].conv0(vol), atol=1e-5)
            got = cost_head(skip, *CostRestGraph(model, s)(skip))
            assert torch.allclose(got, model.cost_regularization[s](vol), atol=1e-4)
        im = torch.rand(1, 3, 64, 96)
        dp = torch.rand(1, 32, 48) * 300 + 500
        dr = torch.tensor([[425.0, 931.15, 2.65]])
        want = RefineGraph(model)(im, dp, dr)
        res = RefineResGraph(model)(im, dp, dr)
        assert torch.allclose(refine_from_res(dp, res, dr), want, atol=1e-3)
        # the residual is local: a band of rows with an 8-row margin matches the whole image's
        band = RefineResGraph(model)(im[:, :, 16:64], dp[:, 8:32], dr)
        assert torch.allclose(band[:, 8:], res[:, 24:], atol=1e-5)


@pytest.mark.parametrize("size", [(128, 192), (192, 320)])
def test_fused_graphs_match_pytorch(exported: tuple[CDSMVSNet, Path], size: tuple[int, int]) -> None:
    model, out = exported
    g = GraphSet(out, threads=2)
    torch.manual_seed(3)
    h, w = size
    p = 2
    with torch.no_grad():
        ref, src, epi = _pairs_batch(h, w, p)
        want = FeatureGraph(model, 0.01)(torch.cat([ref.expand(p, -1, -1, -1), src]), epi)
        b_ref = g.run("feature_stem", image=ref.numpy())
        b_src = g.run("feature_stem", image=src.numpy())
        names = ("branch0", "branch1", "branch2")
        got_ref = g.run("feature_tail", **dict(zip(names, b_ref, strict=True)), epipole=epi[:p].numpy())
        got_src = g.run("feature_tail", **dict(zip(names, b_src, strict=True)), epipole=epi[p:].numpy())
        for a, r, s in zip(want, got_ref, got_src, strict=True):
            b = np.concatenate([r, s])
            assert a.shape == b.shape
            assert frac_close(a.numpy(), b, 1e-4) >= 0.999
        for s, (c, d) in enumerate(zip((32, 16, 8), (48, 32, 8), strict=True)):
            hs, ws = h // 2 ** (3 - s), w // 2 ** (3 - s)
            ent = torch.rand(3, 1, hs, ws) * 3
            cv = torch.rand(3, 1, hs, ws)
            (vis,) = g.run(f"stage{s + 1}_vis", entropy=ent.numpy(), ref_curvature=cv.numpy())
            assert frac_close(VisGraph(model, s)(ent, cv).numpy(), vis, 1e-5) >= 0.999
            iv = 2.65
            hyp = (425 + iv * 4 * torch.arange(d, dtype=torch.float32)).view(1, d, 1, 1).expand(1, d, hs, ws)
            cost = torch.randn(1, c, d, hs, ws) * 0.3
            padded = np.pad(cost.numpy(), ((0, 0), (0, 0), (1, 1), (0, 0), (0, 0)))
            (skip,) = g.run(f"stage{s + 1}_conv0", cost=padded)
            rest = [torch.from_numpy(a) for a in g.run(f"stage{s + 1}_cost_rest", skip=skip)]
            dep, conf, _ = depth_and_confidence(model.cost_regularization[s](cost), hyp)
            dep_o, conf_o, _ = depth_and_confidence(cost_head(torch.from_numpy(skip), *rest), hyp)
            err = np.abs(dep.numpy() - dep_o.numpy()) / iv
            assert np.percentile(err, 99) <= 0.01 and np.percentile(err, 99.9) <= 0.05
            assert np.percentile(np.abs(conf.numpy() - conf_o.numpy()), 99.9) <= 5e-3
        im = torch.rand(1, 3, h, w)
        dp = torch.rand(1, h // 2, w // 2) * 300 + 500
        dr = torch.tensor([[425.0, 931.15, 2.65]])
        want = RefineGraph(model)(im, dp, dr).numpy()
        (res,) = g.run("refine_res", image=im.numpy(), depth=dp.numpy(), depth_range=dr.numpy())
        got = refine_from_res(dp, torch.from_numpy(res), dr).numpy()
        err = np.abs(want - got) / 2.65
        assert np.percentile(err, 99) <= 0.01 and np.percentile(err, 99.9) <= 0.05


def test_kernel_weights_graph_returns_the_folded_weights(exported: tuple[CDSMVSNet, Path]) -> None:
    """The weights graph hands out exactly ``kernel_weights``, and the folded tensors compute what
    the layers they come from compute (the engine's native kernels rely on both)."""
    import onnxruntime as ort
    import torch.nn.functional as F

    model, out = exported
    sess = ort.InferenceSession(str(out / "kernel_weights.onnx"), providers=["CPUExecutionProvider"])
    assert sess.get_inputs() == []
    got = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {}), strict=True))
    want = kernel_weights(model, 0.01)
    assert set(got) == set(want)
    for k, v in want.items():
        np.testing.assert_array_equal(got[k], v.numpy(), err_msg=k)

    @torch.no_grad()
    def check() -> None:
        torch.manual_seed(1)
        for s in range(3):
            c = model.cost_regularization[s].conv0.conv.in_channels
            x = torch.randn(1, c, 5, 8, 12)
            ref = Conv0Graph(model, s)(x)
            w, b = want[f"stage{s + 1}.conv0.weight"], want[f"stage{s + 1}.conv0.bias"]
            np.testing.assert_allclose(F.conv3d(x, w, b, padding=(0, 1, 1)).relu(), ref, atol=1e-5)
            # The rest of the U-Net's body from its folded layers.
            skip = torch.rand(1, 8, 8, 16, 24)

            def body(x: torch.Tensor, k: int, stride: int = 1, s: int = s) -> torch.Tensor:
                w, b = want[f"stage{s + 1}.conv{k}.weight"], want[f"stage{s + 1}.conv{k}.bias"]
                return F.conv3d(x, w, b, stride=stride, padding=1).relu()

            def up(x: torch.Tensor, k: int, s: int = s) -> torch.Tensor:
                w, b = want[f"stage{s + 1}.conv{k}.weight"], want[f"stage{s + 1}.conv{k}.bias"]
                return F.conv_transpose3d(x, w, b, stride=2, padding=1, output_padding=1).relu()

            c2 = body(body(skip, 1, 2), 2)
            c4 = body(body(c2, 3, 2), 4)
            x = c4 + up(body(body(c4, 5, 2), 6), 7)
            coarse, head = CostRestGraph(model, s)(skip)
            np.testing.assert_allclose(c2 + up(x, 9), coarse, atol=1e-5)
            np.testing.assert_array_equal(want[f"stage{s + 1}.head"], head)
            # The visibility network from its folded layers.
            e, k = torch.rand(2, 1, 8, 12) * 3, torch.rand(2, 1, 8, 12)
            y = torch.cat([e, k], dim=1)
            for i in range(3):
                w, b = want[f"stage{s + 1}.vis{i}.weight"], want[f"stage{s + 1}.vis{i}.bias"]
                y = F.conv2d(y, w, b, padding=1).relu()
            y = torch.sigmoid(F.conv2d(y, want[f"stage{s + 1}.vis3.weight"], want[f"stage{s + 1}.vis3.bias"]))
            np.testing.assert_allclose(y, VisGraph(model, s)(e, k), atol=1e-5)
        # The refinement's residual from its folded layers (the transposed convolution too).
        img, dep = torch.rand(1, 3, 16, 24), torch.rand(1, 8, 12) * 100 + 500
        dr = torch.tensor([[425.0, 931.0, 2.65]])
        n = (dep.unsqueeze(1) / 2.65 - 425.0 / 2.65) / ((931.0 - 425.0) / 2.65) * 10.0

        def layer(x: torch.Tensor, name: str) -> torch.Tensor:
            return F.conv2d(x, want[f"refine.{name}.weight"], want[f"refine.{name}.bias"], padding=1).relu()

        b = layer(layer(n, "conv1"), "conv2")
        b = F.conv_transpose2d(
            b, want["refine.deconv.weight"], want["refine.deconv.bias"], stride=2, padding=1, output_padding=1
        ).relu()
        y = layer(torch.cat([b, layer(img, "conv0")], dim=1), "conv3")
        res = F.conv2d(y, want["refine.res.weight"], padding=1).squeeze(1)
        np.testing.assert_allclose(res, RefineResGraph(model)(img, dep, dr), atol=1e-4)
        # One dynamic layer from its merged weights alone: branches, weights, weighted sum.
        dc = FastDynamicConv(model.feature.conv10.conv, 0.01)
        x = torch.randn(2, 16, 12, 20)
        dirs = torch.nn.functional.normalize(torch.randn(2, 2, 12, 20), dim=1)
        d = torch.cat([dirs[:, :1] ** 2, 2 * dirs[:, :1] * dirs[:, 1:], dirs[:, 1:] ** 2], dim=1)
        (ref,) = dc(x, d)
        outs, curvs = [], []
        for k, ks in enumerate((3, 5)):
            y = F.conv2d(x, want[f"conv10.merged{k}.weight"], want[f"conv10.merged{k}.bias"], padding=ks // 2)
            curvs.append((y[:, :3] * d).sum(1, keepdim=True))
            outs.append(y[:, 3:])
        hw, hb = want["conv10.hidden.weight"], want["conv10.hidden.bias"]
        hid = torch.relu(torch.einsum("jk,nkhw->njhw", hw, torch.cat(curvs, 1)) + hb.view(1, -1, 1, 1))
        z = torch.einsum("j,njhw->nhw", want["conv10.logits.weight"][0], hid).unsqueeze(1)
        mix = torch.sigmoid(z) * outs[0] + torch.sigmoid(-z) * outs[1]
        np.testing.assert_allclose(mix, ref, atol=1e-4)

    check()
