"""The exporter's batch-norm folds: IEEE float32 operations, so that an export is the same on
every machine and equals what ``cdsmvs-run models get`` computes (src/reweight/fold.rs)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import numpy_helper

from cdsmvs.export.fold import bn_fold, bn_scale, fusion_folds, ieee_fold
from cdsmvs.export.writer import _export
from cdsmvs.model import ConvBnReLU


def _bn(n: int, seed: int) -> torch.nn.BatchNorm2d:
    gen = torch.Generator().manual_seed(seed)
    bn = torch.nn.BatchNorm2d(n)
    with torch.no_grad():
        bn.weight.copy_(torch.randn(n, generator=gen))
        bn.bias.copy_(torch.randn(n, generator=gen))
        bn.running_mean.copy_(torch.randn(n, generator=gen))
        bn.running_var.copy_(torch.rand(n, generator=gen) * 0.02 + 1e-5)
    return bn.eval()


def test_the_scale_is_correctly_rounded() -> None:
    """Each step rounded once: float64 holds an exact float32 sum's square root to well beyond the
    precision a float32 rounding needs (53 >= 2 * 24 + 2 bits), so rounding it is IEEE sqrt."""
    bn = _bn(100_000, 1)
    var = (bn.running_var.numpy() + np.float32(1e-5)).astype(np.float32)
    root = np.sqrt(var.astype(np.float64)).astype(np.float32)
    want = bn.weight.detach().numpy() / root
    got = bn_scale(bn).numpy()
    assert got.dtype == np.float32
    assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
    scale, shift = bn_fold(bn)
    want_shift = bn.bias.detach().numpy() - bn.running_mean.numpy() * want
    assert np.array_equal(shift.numpy().view(np.uint32), want_shift.view(np.uint32))
    assert np.array_equal(scale.numpy().view(np.uint32), want.view(np.uint32))


class _Two(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.a, self.b = ConvBnReLU(3, 64), ConvBnReLU(64, 64)
        self.a.bn, self.b.bn = _bn(64, 2), _bn(64, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.b(self.a(x))


def test_the_fusion_of_torch_onnx_gets_the_ieee_folds(tmp_path: Path) -> None:
    """torch.onnx fuses each Conv+BatchNorm itself; the exporter replaces what it computed by the
    IEEE fold, and refuses a fold it does not know."""
    model = _Two().eval()
    path = tmp_path / "two.onnx"
    folds = fusion_folds(model)
    _export(model, (torch.rand(1, 3, 8, 8),), path, ["x"], ["y"], {"x": {0: "N"}}, folds)
    inits = {i.name: numpy_helper.to_array(i) for i in onnx.load(str(path)).graph.initializer}
    fused = sorted(n for n in inits if n.startswith("onnx::"))
    assert len(fused) == 4  # two weights, two biases: no BatchNormalization left
    want = []
    for layer in (model.a, model.b):
        scale, shift = bn_fold(layer.bn)
        want += [(layer.conv.weight.detach() * scale.view(-1, 1, 1, 1)).numpy(), shift.numpy()]
    got = [inits[n] for n in fused]
    for w in want:
        assert any(g.shape == w.shape and np.array_equal(g.view(np.uint32), w.view(np.uint32)) for g in got)
    with pytest.raises(ValueError, match="does not reproduce"):
        ieee_fold(b"\0" * 16, folds, "x.onnx: initializer onnx::Conv_1")
