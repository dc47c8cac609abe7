"""Batch-norm folds computed the same on every machine.

torch's CPU float32 ``torch.sqrt`` is not correctly rounded (its vector path lands one unit in the
last place off for about a fifth of inputs, and which ones depends on torch's build and the CPU), so
``gamma / torch.sqrt(var + eps)`` would make the exported weights machine-dependent. These folds
take the same float32 values through IEEE operations (numpy's float32 ``sqrt`` and ``/`` are
correctly rounded), in the order the engine's ``src/reweight/fold.rs`` computes them:
``scale = gamma / sqrt(var + eps)``, then ``shift = beta - mean * scale``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


def _f32(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(torch.float32).cpu().numpy()


@torch.no_grad()
def bn_scale(bn: nn.BatchNorm2d | nn.BatchNorm3d | nn.BatchNorm1d) -> torch.Tensor:
    """``gamma / sqrt(var + eps)`` in float32, each operation correctly rounded."""
    var = _f32(bn.running_var) + np.float32(bn.eps)
    return torch.from_numpy(_f32(bn.weight) / np.sqrt(var))


@torch.no_grad()
def bn_fold(bn: nn.BatchNorm2d | nn.BatchNorm3d | nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """The batch norm as ``x * scale + shift``: ``(scale, beta - mean * scale)`` in float32."""
    scale = bn_scale(bn)
    shift = bn.bias.detach().float() - bn.running_mean.detach().float() * scale
    return scale, shift


Folds = dict[bytes, "np.ndarray | None"]


@torch.no_grad()
def fusion_folds(model: nn.Module) -> Folds:
    """What torch.onnx's eval-mode Conv+BatchNorm fusion makes, mapped to the IEEE fold.

    The exporter fuses every ``conv`` (a Conv2d or Conv3d without bias) followed by its ``bn``
    into one convolution, computing the fold with ``torch.sqrt`` (``var.add(eps).sqrt()``,
    ``gamma.div(...)``, ``w * scale``, ``(0 - mean) * scale + beta``). Keys: the bytes of each
    weight and bias it makes; values: the same fold from :func:`bn_fold` (``None`` where two
    folds torch makes alike differ here, which :func:`ieee_fold` refuses).
    """
    out: Folds = {}

    def put(torch_value: torch.Tensor, ieee: torch.Tensor) -> None:
        key = torch_value.contiguous().numpy().tobytes()
        value = ieee.contiguous().numpy()
        if key in out and (out[key] is None or out[key].tobytes() != value.tobytes()):
            out[key] = None
        else:
            out[key] = value

    for m in model.modules():
        conv, bn = getattr(m, "conv", None), getattr(m, "bn", None)
        if not isinstance(conv, nn.Conv2d | nn.Conv3d) or not isinstance(bn, nn.modules.batchnorm._BatchNorm):
            continue
        if conv.bias is not None:
            raise ValueError(f"{type(m).__name__}: a convolution with a bias before its batch norm")
        w = conv.weight.detach().float()
        view = (-1,) + (1,) * (w.dim() - 1)
        mean, beta = bn.running_mean.detach().float(), bn.bias.detach().float()
        t_scale = bn.weight.detach().float() / torch.sqrt(bn.running_var.detach().float() + bn.eps)
        scale, shift = bn_fold(bn)
        put(w * t_scale.view(view), w * scale.view(view))
        put(torch.zeros_like(mean).sub(mean).mul(t_scale).add(beta), shift)
    return out


def ieee_fold(raw: bytes, folds: Folds, where: str) -> bytes:
    """The IEEE fold for the bytes of a fold torch.onnx made (see :func:`fusion_folds`)."""
    if raw not in folds:
        raise ValueError(f"{where} is a fold torch.onnx made that fusion_folds does not reproduce")
    value = folds[raw]
    if value is None:
        raise ValueError(f"{where}: two batch norms torch folds alike fold differently with IEEE operations")
    return value.tobytes()
