"""Export the network to ONNX, one graph per stage, with a manifest the Rust engine checks.

``python -m cdsmvs.export --checkpoint X --out DIR``

Warping and the hypothesis schedule stay out of the graphs: the engine does them.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import tempfile
import warnings
from pathlib import Path
from typing import Any

import onnx
import torch
import torch.nn as nn
import torch.nn.functional as F

from .checkpoint import load_model
from .model import (
    DEFAULT_TEMPERATURE,
    CDSMVSNet,
    CostRegNet,
    DynamicConv,
    depth_and_confidence,
    direction_field,
)

OPSET = 17
# onnxruntime 1.31 reads IR versions up to 11; the onnx package may write newer ones.
IR_VERSION = 8
MANIFEST_VERSION = 3
CHANNELS = (32, 16, 8)
NDEPTHS = (48, 32, 8)
RATIOS = (4.0, 1.5, 0.75)


class FeatureGraph(nn.Module):
    def __init__(self, model: CDSMVSNet, temperature: float) -> None:
        super().__init__()
        self.feature = model.feature
        self.temperature = temperature

    def forward(self, image: torch.Tensor, epipole: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.feature(image, epipole, self.temperature)
        f, c = out.features, out.curvatures
        return f[0], c[0], f[1], c[1], f[2], c[2]


# ----------------------------------------------------------------------------------------------
# Graph variants the engine prefers: the same maths arranged for ONNX Runtime on the CPU.
# ----------------------------------------------------------------------------------------------


def _direction_products(epipole: torch.Tensor, height: int, width: int, level: int) -> torch.Tensor:
    """``cat(u*u, 2*u*v, v*v)`` of the level's direction field, ``[N, 3, H, W]``."""
    d = direction_field(epipole, height, width, level)
    u, v = d[:, 0:1], d[:, 1:2]
    return torch.cat([u * u, 2.0 * u * v, v * v], dim=1)


class FastDynamicConv(nn.Module):
    """:class:`DynamicConv` with each kernel size's attention and feature convolutions merged.

    ``convs[k]`` and ``att_convs[k]`` read the same input with the same kernel, so one convolution
    with ``3 + cout`` outputs computes both (ONNX Runtime pads output channels to blocks of 16, so
    the 3-channel attention convolution alone costs as much as the feature one). The softmax over
    the K kernels at temperature ``T`` is written out per pixel (ONNX Runtime's channel-axis softmax
    transposes the whole tensor twice), with ``1/T`` folded into the last 1x1 convolution.
    """

    def __init__(self, dc: DynamicConv, temperature: float) -> None:
        super().__init__()
        self.k = len(dc.kernel_sizes)
        self.cout = dc.convs[0].out_channels
        self.merged = nn.ModuleList()
        for att, conv in zip(dc.att_convs, dc.convs, strict=True):
            ks = conv.kernel_size[0]
            m = nn.Conv2d(conv.in_channels, 3 + self.cout, ks, padding=(ks - 1) // 2, bias=True)
            with torch.no_grad():
                m.weight.copy_(torch.cat([att.weight, conv.weight], dim=0))
                bias = torch.zeros(3 + self.cout)
                if conv.bias is not None:
                    bias[3:] = conv.bias
                m.bias.copy_(bias)
            self.merged.append(m)
        first, bn, _, last = dc.att_weights
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        self.hidden = nn.Conv2d(self.k, 4, 1, bias=True)
        with torch.no_grad():
            self.hidden.weight.copy_(first.weight * scale.view(4, 1, 1, 1))
            self.hidden.bias.copy_(bn.bias - bn.running_mean * scale)
        w = last.weight.detach() / temperature  # [K, 4, 1, 1]
        if self.k == 2:
            # softmax of two logits: w0 = sigmoid(l0 - l1)
            w = w[0:1] - w[1:2]
        self.logits = nn.Conv2d(4, w.shape[0], 1, bias=False)
        with torch.no_grad():
            self.logits.weight.copy_(w)

    def branches(self, x: torch.Tensor, dirs: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Per kernel: curvature ``[N,1,H,W]`` and feature branch ``[N,cout,H,W]``.

        ``x`` may have batch 1 against ``dirs`` of batch N (a shared input): the curvatures broadcast.
        """
        curvs, outs = [], []
        for m in self.merged:
            a, o = torch.split(m(x), [3, self.cout], dim=1)
            curvs.append((a * dirs).sum(dim=1, keepdim=True))
            outs.append(o)
        return curvs, outs

    def weights(self, curv: torch.Tensor) -> list[torch.Tensor]:
        """The K softmax weights ``[N,1,H,W]`` of the curvatures ``[N,K,H,W]``."""
        z = self.logits(torch.relu(self.hidden(curv)))
        if self.k == 2:
            w0 = torch.sigmoid(z)
            return [w0, torch.sigmoid(-z)]
        e = torch.exp(z - z.amax(dim=1, keepdim=True))
        w = e / e.sum(dim=1, keepdim=True)
        return list(torch.split(w, 1, dim=1))

    def forward(self, x: torch.Tensor, dirs: torch.Tensor, with_nc: bool = False) -> tuple[torch.Tensor, ...]:
        curvs, outs = self.branches(x, dirs)
        ws = self.weights(torch.cat(curvs, dim=1))
        out = ws[0] * outs[0]
        for w, o in zip(ws[1:], outs[1:], strict=True):
            out = out + w * o
        if not with_nc:
            return (out,)
        nc = ws[0] * curvs[0]
        for w, c in zip(ws[1:], curvs[1:], strict=True):
            nc = nc + w * c
        return out, nc


def _instance_norm(x: torch.Tensor) -> torch.Tensor:
    """``F.instance_norm(x)`` (no affine, eps 1e-5) with torch's accuracy on large maps.

    ONNX Runtime's InstanceNormalization sums a whole plane in float32 lanes: at 768x576 its
    statistics are ~40x less accurate than torch's, and at temperature 0.01 the dynamic
    convolutions amplify that into different kernel choices. Row means, then the mean of the rows
    (two short sums), and a centred second pass keep the error at torch's level.
    """
    mean = x.mean(dim=3, keepdim=True).mean(dim=2, keepdim=True)
    xc = x - mean
    var = (xc * xc).mean(dim=3, keepdim=True).mean(dim=2, keepdim=True)
    return xc / torch.sqrt(var + 1e-5)


def _block(y: torch.Tensor) -> torch.Tensor:
    return F.leaky_relu(_instance_norm(y), 0.1)


def _conv_block(block: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """A :class:`ConvBlock` (conv -> instance norm -> LeakyReLU) with :func:`_instance_norm`."""
    return _block(block.conv(x))


def _inner_block(block: nn.Module, coarse: torch.Tensor, fine: torch.Tensor) -> torch.Tensor:
    """``ConvBlock(1x1)(cat(nearest_up2(coarse), fine))`` without the concatenation.

    A 1x1 convolution of a concatenation is the sum of the two parts' convolutions, and it
    commutes with nearest upsampling, so the coarse part is convolved at its own resolution.
    """
    wgt = block.conv.weight
    cc = coarse.shape[1]
    up = F.interpolate(F.conv2d(coarse, wgt[:, :cc]), scale_factor=2.0, mode="nearest")
    return _block(up + F.conv2d(fine, wgt[:, cc:]))


class FeatureStemGraph(nn.Module):
    """The first layer's convolutions on half-resolution images (``image [N,3,h,w]``).

    Returns per kernel size of ``conv00`` its merged attention and feature branches
    ``[N, 3 + 8, h, w]`` (``branch0``, ``branch1``, ``branch2``). They depend on the image alone, so
    the engine computes the reference's once and shares it between all pairs of the view: only
    the epipole-dependent weighting, in :class:`FeatureTailGraph`, differs per pair.
    """

    def __init__(self, model: CDSMVSNet, temperature: float) -> None:
        super().__init__()
        self.conv00 = FastDynamicConv(model.feature.conv00.conv, temperature)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(m(image) for m in self.conv00.merged)


class FeatureTailGraph(nn.Module):
    """The rest of the feature network from :class:`FeatureStemGraph`'s branches.

    Inputs: ``branch0..2 [B,11,h,w]`` and ``epipole [N,3]`` (half-resolution homogeneous) with
    ``B = N`` (one image each) or ``B = 1`` (one image shared by N pairs: the reference). Outputs as
    :class:`FeatureGraph` for the N images. Instance normalisation is :func:`_instance_norm`, for
    torch's accuracy at large sizes.
    """

    def __init__(self, model: CDSMVSNet, temperature: float) -> None:
        super().__init__()
        f = model.feature
        t = temperature
        self.conv00 = FastDynamicConv(f.conv00.conv, t)
        self.conv01 = FastDynamicConv(f.conv01.conv, t)
        self.downsample1 = f.downsample1
        self.conv10 = FastDynamicConv(f.conv10.conv, t)
        self.conv11 = FastDynamicConv(f.conv11.conv, t)
        self.downsample2 = f.downsample2
        self.conv20 = FastDynamicConv(f.conv20.conv, t)
        self.conv21 = FastDynamicConv(f.conv21.conv, t)
        self.out1 = FastDynamicConv(f.out1, t)
        self.inner1 = f.inner1
        self.out2 = FastDynamicConv(f.out2, t)
        self.inner2 = f.inner2
        self.out3 = FastDynamicConv(f.out3, t)

    def forward(
        self, branch0: torch.Tensor, branch1: torch.Tensor, branch2: torch.Tensor, epipole: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        h, w = branch0.shape[-2:]
        d0 = _direction_products(epipole, h, w, 0)
        d1 = _direction_products(epipole, (h + 1) // 2, (w + 1) // 2, 1)
        d2 = _direction_products(epipole, (h + 3) // 4, (w + 3) // 4, 2)

        c = self.conv00
        curvs, outs = [], []
        for y in (branch0, branch1, branch2):
            a, o = torch.split(y, [3, c.cout], dim=1)
            curvs.append((a * d0).sum(dim=1, keepdim=True))
            outs.append(o)
        ws = c.weights(torch.cat(curvs, dim=1))
        y = ws[0] * outs[0]
        for k in range(1, c.k):
            y = y + ws[k] * outs[k]
        x = _block(y)

        (y,) = self.conv01(x, d0)
        c01 = _block(y)
        x = _conv_block(self.downsample1, c01)
        (y,) = self.conv10(x, d1)
        x = _block(y)
        (y,) = self.conv11(x, d1)
        c11 = _block(y)
        x = _conv_block(self.downsample2, c11)
        (y,) = self.conv20(x, d2)
        x = _block(y)
        (y,) = self.conv21(x, d2)
        c21 = _block(y)

        f1, nc1 = self.out1(c21, d2, True)
        f1 = torch.tanh(_instance_norm(f1))
        x = _inner_block(self.inner1, c21, c11)
        f2, nc2 = self.out2(x, d1, True)
        f2 = torch.tanh(_instance_norm(f2))
        x = _inner_block(self.inner2, f2, c01)
        f3, nc3 = self.out3(x, d0, True)
        f3 = torch.tanh(_instance_norm(f3))
        return f1, nc1.abs(), f2, nc2.abs(), f3, nc3.abs()


class VisGraph(nn.Module):
    """``Vis_s``: the visibility of each pair from its entropy and the reference's ``|NC|``."""

    def __init__(self, model: CDSMVSNet, stage: int) -> None:
        super().__init__()
        self.vis = model.stage_net.vis[stage]

    def forward(self, entropy: torch.Tensor, ref_curvature: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.vis(torch.cat([entropy, ref_curvature], dim=1)))


HEAD_LEN = 16 * 8 * 27 + 8 + 8 + 8 * 27


class Conv0Graph(nn.Module):
    """The first layer of the stage's 3D U-Net on a slab of hypotheses of the cost volume.

    ``cost [N, C, S + 2, H, W]`` holds S hypotheses and one more on each side (zeros past the
    volume's ends): the convolution pads only height and width, so slabs compute the volume's
    ``conv0`` exactly while the engine never holds the whole cost volume.
    """

    def __init__(self, model: CDSMVSNet, stage: int) -> None:
        super().__init__()
        self.block = model.cost_regularization[stage].conv0

    def forward(self, cost: torch.Tensor) -> torch.Tensor:
        b = self.block
        return F.relu(b.bn(F.conv3d(cost, b.conv.weight, padding=(0, 1, 1))))


class CostRestGraph(nn.Module):
    """The stage's 3D U-Net after ``conv0`` and up to its last transposed convolution.

    Input ``skip``, ``conv0``'s output ``[N,8,D,H,W]``. Outputs ``coarse`` (the input of
    ``conv11``, ``[N,16,D/2,H/2,W/2]``) and ``head``, the weights of the rest as one vector:
    ``conv11``'s ``[16, 8, 3, 3, 3]`` (in, out, kd, kh, kw), its batch norm folded to a scale and
    a shift ``[8]`` each, and ``prob``'s ``[8, 3, 3, 3]``. The engine computes
    ``prob(skip + ReLU(BN(conv11(coarse))))`` and the softmax itself (:func:`cost_head`): ONNX
    Runtime's transposed convolution and single-output convolution are its slowest operators
    on these volumes.
    """

    def __init__(self, model: CDSMVSNet, stage: int) -> None:
        super().__init__()
        self.reg: CostRegNet = model.cost_regularization[stage]
        bn = self.reg.conv11.bn
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        shift = bn.bias - bn.running_mean * scale
        head = torch.cat(
            [self.reg.conv11.conv.weight.flatten(), scale, shift, self.reg.prob.weight.flatten()]
        ).detach()
        assert head.numel() == HEAD_LEN
        self.register_buffer("head", head)

    def forward(self, skip: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r = self.reg
        c2 = r.conv2(r.conv1(skip))
        c4 = r.conv4(r.conv3(c2))
        x = r.conv6(r.conv5(c4))
        x = c4 + r.conv7(x)
        x = c2 + r.conv9(x)
        return x, self.head + 0.0


def cost_head(skip: torch.Tensor, coarse: torch.Tensor, head: torch.Tensor) -> torch.Tensor:
    """What the engine computes from :class:`CostRestGraph`'s outputs: the logits ``[N,D,H,W]``."""
    n1 = 16 * 8 * 27
    w = head[:n1].view(16, 8, 3, 3, 3)
    scale, shift = head[n1 : n1 + 8], head[n1 + 8 : n1 + 16]
    p = head[n1 + 16 :].view(1, 8, 3, 3, 3)
    t = F.conv_transpose3d(coarse, w, stride=2, padding=1, output_padding=1)
    y = skip + F.relu(t * scale.view(1, 8, 1, 1, 1) + shift.view(1, 8, 1, 1, 1))
    return F.conv3d(y, p, padding=1).squeeze(1)


class PairGraph(nn.Module):
    def __init__(self, model: CDSMVSNet, stage: int) -> None:
        super().__init__()
        self.stage_net = model.stage_net
        self.stage = stage

    def forward(
        self, ref_feature: torch.Tensor, warped: torch.Tensor, ref_curvature: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        weighted, vis, _ = self.stage_net.pair(self.stage, ref_feature, warped, ref_curvature)
        return weighted, vis


class RegGraph(nn.Module):
    def __init__(self, model: CDSMVSNet, stage: int) -> None:
        super().__init__()
        self.reg = model.cost_regularization[stage]

    def forward(
        self, volume: torch.Tensor, vis_sum: torch.Tensor, hypotheses: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        cost = volume / (vis_sum.unsqueeze(2) + 1e-6)
        return depth_and_confidence(self.reg(cost), hypotheses)


class RefineGraph(nn.Module):
    def __init__(self, model: CDSMVSNet) -> None:
        super().__init__()
        self.refine = model.refine_network

    def forward(self, image: torch.Tensor, depth: torch.Tensor, depth_range: torch.Tensor) -> torch.Tensor:
        return self.refine(image, depth, depth_range[:, 0], depth_range[:, 1], depth_range[:, 2])


class RefineResGraph(nn.Module):
    """The refinement network's residual alone (``res`` of spec section 5, ``[N, H, W]``).

    Everything in it is a local convolution, so the engine runs it on bands of rows (with a
    margin wider than its receptive field) to bound memory at large sizes, and adds the globally
    upsampled depth itself: the ``align_corners=True`` upsampling depends on the whole image.
    """

    def __init__(self, model: CDSMVSNet) -> None:
        super().__init__()
        self.refine = model.refine_network

    def forward(self, image: torch.Tensor, depth: torch.Tensor, depth_range: torch.Tensor) -> torch.Tensor:
        r = self.refine
        iv = depth_range[:, 2].view(-1, 1, 1, 1)
        dmin = depth_range[:, 0].view(-1, 1, 1, 1) / iv
        dmax = depth_range[:, 1].view(-1, 1, 1, 1) / iv
        n = (depth.unsqueeze(1) / iv - dmin) / (dmax - dmin) * 10.0
        a = r.conv0(image)
        b = F.relu(r.bn(r.deconv(r.conv2(r.conv1(n)))))
        return r.res(r.conv3(torch.cat([b, a], dim=1))).squeeze(1)


def refine_from_res(depth: torch.Tensor, res: torch.Tensor, depth_range: torch.Tensor) -> torch.Tensor:
    """The refined depth from :class:`RefineResGraph`'s residual, as the engine forms it."""
    iv = depth_range[:, 2].view(-1, 1, 1, 1)
    dmin = depth_range[:, 0].view(-1, 1, 1, 1) / iv
    dmax = depth_range[:, 1].view(-1, 1, 1, 1) / iv
    n = (depth.unsqueeze(1) / iv - dmin) / (dmax - dmin) * 10.0
    up = F.interpolate(n, scale_factor=2.0, mode="bilinear", align_corners=True)
    return (((up + res.unsqueeze(1)) / 10.0 * (dmax - dmin) + dmin) * iv).squeeze(1)


DYNAMIC_LAYERS = ("conv00", "conv01", "conv10", "conv11", "conv20", "conv21", "out1", "out2", "out3")


@torch.no_grad()
def kernel_weights(model: CDSMVSNet, temperature: float) -> dict[str, torch.Tensor]:
    """The weights of the engine's native kernels, folded as :class:`FastDynamicConv` folds them.

    Per dynamic layer ``L``: ``L.merged{k}.weight [3+cout, cin, ks, ks]`` and ``.bias [3+cout]``
    (attention and feature convolution of kernel size ``k`` in one), ``L.hidden.weight [4, K]``
    and ``.bias [4]`` (the first 1x1 convolution with its batch norm), ``L.logits.weight [K', 4]``
    (``1/T`` folded in; ``K' = 1`` holds ``l0 - l1`` when ``K = 2``). Plain layers:
    ``downsample1/2.weight``, ``inner1/2.weight [cout, cin]``. Per stage ``s``:
    ``stage{s}.conv0.weight [8, C, 3, 3, 3]`` and ``.bias [8]`` (its batch norm folded in), the
    rest of the 3D U-Net's body ``stage{s}.conv{1..7,9}.weight/.bias`` (folded likewise; conv7 and
    conv9 are ConvTranspose3d ``[in, out, 3, 3, 3]``, their scale folded along dim 1),
    ``stage{s}.head`` (the same values as :class:`CostRestGraph`'s ``head`` output), and
    its visibility network: ``stage{s}.vis{0,1,2}.weight [16, cin, 3, 3]`` and ``.bias [16]``
    (batch norms folded in, ReLU after each), ``stage{s}.vis3.weight [1, 16, 1, 1]``, ``.bias [1]``.
    The refinement: ``refine.conv{0,1,2,3}.weight/.bias`` (ConvBnReLU, folded), ``refine.deconv``
    (ConvTranspose2d ``[in, out, 3, 3]`` with its batch norm folded; ReLU after) and
    ``refine.res.weight [1, 8, 3, 3]``.
    """
    f = model.feature
    out: dict[str, torch.Tensor] = {}
    for name in DYNAMIC_LAYERS:
        layer = getattr(f, name)
        dc = FastDynamicConv(layer if isinstance(layer, DynamicConv) else layer.conv, temperature)
        for k, m in enumerate(dc.merged):
            out[f"{name}.merged{k}.weight"] = m.weight
            out[f"{name}.merged{k}.bias"] = m.bias
        out[f"{name}.hidden.weight"] = dc.hidden.weight.flatten(1)
        out[f"{name}.hidden.bias"] = dc.hidden.bias
        out[f"{name}.logits.weight"] = dc.logits.weight.flatten(1)
    out["downsample1.weight"] = f.downsample1.conv.weight
    out["downsample2.weight"] = f.downsample2.conv.weight
    out["inner1.weight"] = f.inner1.conv.weight.flatten(1)
    out["inner2.weight"] = f.inner2.conv.weight.flatten(1)
    for s, reg in enumerate(model.cost_regularization):
        bn = reg.conv0.bn
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        out[f"stage{s + 1}.conv0.weight"] = reg.conv0.conv.weight * scale.view(-1, 1, 1, 1, 1)
        out[f"stage{s + 1}.conv0.bias"] = bn.bias - bn.running_mean * scale
        for k in (1, 2, 3, 4, 5, 6, 7, 9):
            layer = getattr(reg, f"conv{k}")
            bn = layer.bn
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            # ConvTranspose3d weights are [in, out, kd, kh, kw]: the scale runs along dim 1.
            view = (1, -1, 1, 1, 1) if k in (7, 9) else (-1, 1, 1, 1, 1)
            out[f"stage{s + 1}.conv{k}.weight"] = layer.conv.weight * scale.view(*view)
            out[f"stage{s + 1}.conv{k}.bias"] = bn.bias - bn.running_mean * scale
        out[f"stage{s + 1}.head"] = CostRestGraph(model, s).head
        vis = model.stage_net.vis[s]
        for k in range(3):
            bn = vis[k].bn
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            out[f"stage{s + 1}.vis{k}.weight"] = vis[k].conv.weight * scale.view(-1, 1, 1, 1)
            out[f"stage{s + 1}.vis{k}.bias"] = bn.bias - bn.running_mean * scale
        out[f"stage{s + 1}.vis3.weight"] = vis[3].weight
        out[f"stage{s + 1}.vis3.bias"] = vis[3].bias
    r = model.refine_network
    for name, layer in (("conv0", r.conv0), ("conv1", r.conv1), ("conv2", r.conv2), ("conv3", r.conv3)):
        scale = layer.bn.weight / torch.sqrt(layer.bn.running_var + layer.bn.eps)
        out[f"refine.{name}.weight"] = layer.conv.weight * scale.view(-1, 1, 1, 1)
        out[f"refine.{name}.bias"] = layer.bn.bias - layer.bn.running_mean * scale
    scale = r.bn.weight / torch.sqrt(r.bn.running_var + r.bn.eps)
    out["refine.deconv.weight"] = r.deconv.weight * scale.view(1, -1, 1, 1)
    out["refine.deconv.bias"] = r.bn.bias - r.bn.running_mean * scale
    out["refine.res.weight"] = r.res.weight
    return {k: v.detach().float().contiguous() for k, v in out.items()}


def _export_constants(tensors: dict[str, torch.Tensor], path: Path) -> None:
    """A graph without inputs whose outputs are ``tensors``: weights that travel, checksummed,
    with the other graphs and that ONNX Runtime hands to the engine like any output."""
    inits, nodes, outputs = [], [], []
    for i, (name, t) in enumerate(tensors.items()):
        arr = t.numpy()
        inits.append(onnx.numpy_helper.from_array(arr, f"c{i}"))
        nodes.append(onnx.helper.make_node("Identity", [f"c{i}"], [name]))
        outputs.append(onnx.helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, list(arr.shape)))
    graph = onnx.helper.make_graph(nodes, "kernel_weights", [], outputs, initializer=inits)
    proto = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", OPSET)])
    proto.ir_version = IR_VERSION
    onnx.checker.check_model(proto)
    tmp = path.with_name(path.name + ".tmp.onnx")
    onnx.save(proto, str(tmp))
    os.replace(tmp, path)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _export(
    module: nn.Module,
    args: tuple[torch.Tensor, ...],
    path: Path,
    inputs: list[str],
    outputs: list[str],
    axes: dict[str, dict[int, str]],
) -> None:
    module.eval()
    tmp = path.with_name(path.name + ".tmp.onnx")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            args,
            str(tmp),
            input_names=inputs,
            output_names=outputs,
            dynamic_axes=axes,
            opset_version=OPSET,
            do_constant_folding=True,
            dynamo=False,
        )
    proto = onnx.load(str(tmp))
    # An output that is a constant keeps its initializer's name: give it the requested one.
    for out_vi, name in zip(proto.graph.output, outputs, strict=True):
        if out_vi.name != name:
            proto.graph.node.append(onnx.helper.make_node("Identity", [out_vi.name], [name]))
            out_vi.name = name
    proto.ir_version = min(proto.ir_version, IR_VERSION)
    onnx.checker.check_model(proto)
    onnx.save(proto, str(tmp))
    os.replace(tmp, path)


def _io_spec(path: Path) -> dict[str, Any]:
    proto = onnx.load(str(path))

    def dims(vi: Any) -> list[int | str]:
        return [d.dim_param if d.dim_param else int(d.dim_value) for d in vi.type.tensor_type.shape.dim]

    return {
        "inputs": [{"name": i.name, "shape": dims(i)} for i in proto.graph.input],
        "outputs": [{"name": o.name, "shape": dims(o)} for o in proto.graph.output],
    }


@torch.no_grad()  # a decorator: no global side effect on the caller's autograd state
def export_all(
    model: CDSMVSNet,
    out_dir: str | Path,
    checkpoint: str,
    temperature: float = DEFAULT_TEMPERATURE,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write every graph and ``manifest.json`` to ``out_dir``; returns the manifest."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model.eval()
    h, w = 64, 80
    graphs: dict[str, dict[str, Any]] = {}

    def record(key: str, file: str) -> None:
        p = out / file
        graphs[key] = {"file": file, "sha256": _sha256(p), **_io_spec(p)}

    img = torch.rand(2, 3, h, w)
    epi = torch.tensor([[-500.0, 300.0, 1.0], [900.0, -40.0, 1.0]])
    _export(
        FeatureGraph(model, temperature),
        (img, epi),
        out / "feature.onnx",
        ["image", "epipole"],
        ["feature1", "curvature1", "feature2", "curvature2", "feature3", "curvature3"],
        {
            "image": {0: "N", 2: "H", 3: "W"},
            "epipole": {0: "N"},
            **{f"feature{s}": {0: "N", 2: f"H{s}", 3: f"W{s}"} for s in (1, 2, 3)},
            **{f"curvature{s}": {0: "N", 2: f"H{s}", 3: f"W{s}"} for s in (1, 2, 3)},
        },
    )
    record("feature", "feature.onnx")
    stem = FeatureStemGraph(model, temperature)
    _export(
        stem,
        (img,),
        out / "feature_stem.onnx",
        ["image"],
        ["branch0", "branch1", "branch2"],
        {"image": {0: "N", 2: "H", 3: "W"}, **{f"branch{k}": {0: "N", 2: "H", 3: "W"} for k in range(3)}},
    )
    record("feature_stem", "feature_stem.onnx")
    branches = stem(img)
    _export(
        FeatureTailGraph(model, temperature),
        (*branches, epi),
        out / "feature_tail.onnx",
        ["branch0", "branch1", "branch2", "epipole"],
        ["feature1", "curvature1", "feature2", "curvature2", "feature3", "curvature3"],
        {
            **{f"branch{k}": {0: "B", 2: "H", 3: "W"} for k in range(3)},
            "epipole": {0: "N"},
            **{f"feature{s}": {0: "N", 2: f"H{s}", 3: f"W{s}"} for s in (1, 2, 3)},
            **{f"curvature{s}": {0: "N", 2: f"H{s}", 3: f"W{s}"} for s in (1, 2, 3)},
        },
    )
    record("feature_tail", "feature_tail.onnx")
    for s in range(3):
        c, d = CHANNELS[s], NDEPTHS[s]
        hs, ws = 16, 24
        vol_axes = {0: "N", 2: "D", 3: "H", 4: "W"}
        img_axes = {0: "N", 2: "H", 3: "W"}
        name = f"stage{s + 1}_pair.onnx"
        _export(
            PairGraph(model, s),
            (torch.randn(1, c, hs, ws), torch.randn(1, c, d, hs, ws), torch.rand(1, 1, hs, ws)),
            out / name,
            ["ref_feature", "warped", "ref_curvature"],
            ["weighted", "vis"],
            {
                "ref_feature": img_axes,
                "warped": vol_axes,
                "ref_curvature": img_axes,
                "weighted": vol_axes,
                "vis": img_axes,
            },
        )
        record(f"stage{s + 1}_pair", name)
        name = f"stage{s + 1}_reg.onnx"
        hyp = torch.linspace(400, 900, d).view(1, d, 1, 1).expand(1, d, hs, ws).contiguous()
        _export(
            RegGraph(model, s),
            (torch.randn(1, c, d, hs, ws), torch.rand(1, 1, hs, ws) + 0.5, hyp),
            out / name,
            ["volume", "vis_sum", "hypotheses"],
            ["depth", "confidence", "prob"],
            {
                "volume": vol_axes,
                "vis_sum": img_axes,
                "hypotheses": {0: "N", 1: "D", 2: "H", 3: "W"},
                "depth": {0: "N", 1: "H", 2: "W"},
                "confidence": {0: "N", 1: "H", 2: "W"},
                "prob": {0: "N", 1: "D", 2: "H", 3: "W"},
            },
        )
        record(f"stage{s + 1}_reg", name)
        name = f"stage{s + 1}_vis.onnx"
        _export(
            VisGraph(model, s),
            (torch.rand(3, 1, hs, ws) * 3, torch.rand(3, 1, hs, ws)),
            out / name,
            ["entropy", "ref_curvature"],
            ["vis"],
            {"entropy": img_axes, "ref_curvature": img_axes, "vis": img_axes},
        )
        record(f"stage{s + 1}_vis", name)
        name = f"stage{s + 1}_conv0.onnx"
        _export(
            Conv0Graph(model, s),
            (torch.randn(1, c, d + 2, hs, ws),),
            out / name,
            ["cost"],
            ["skip"],
            {"cost": vol_axes, "skip": vol_axes},
        )
        record(f"stage{s + 1}_conv0", name)
        name = f"stage{s + 1}_cost_rest.onnx"
        _export(
            CostRestGraph(model, s),
            (torch.randn(1, 8, d, hs, ws).relu(),),
            out / name,
            ["skip"],
            ["coarse", "head"],
            {"skip": vol_axes, "coarse": vol_axes},
        )
        record(f"stage{s + 1}_cost_rest", name)
    refine_args = (
        torch.rand(1, 3, 2 * h, 2 * w),
        torch.rand(1, h, w) * 100 + 500,
        torch.tensor([[425.0, 931.0, 2.65]]),
    )
    for key, graph, output in (
        ("refine", RefineGraph(model), "refined"),
        ("refine_res", RefineResGraph(model), "res"),
    ):
        _export(
            graph,
            refine_args,
            out / f"{key}.onnx",
            ["image", "depth", "depth_range"],
            [output],
            {
                "image": {0: "N", 2: "H", 3: "W"},
                "depth": {0: "N", 1: "Hh", 2: "Wh"},
                "depth_range": {0: "N"},
                output: {0: "N", 1: "H", 2: "W"},
            },
        )
        record(key, f"{key}.onnx")

    _export_constants(kernel_weights(model, temperature), out / "kernel_weights.onnx")
    record("kernel_weights", "kernel_weights.onnx")

    manifest: dict[str, Any] = {
        "format": "cdsmvs-onnx",
        "version": MANIFEST_VERSION,
        "opset": OPSET,
        "ir_version": IR_VERSION,
        "checkpoint": checkpoint,
        "temperature": temperature,
        "channels": list(CHANNELS),
        "ndepths": list(NDEPTHS),
        "interval_ratios": list(RATIOS),
        "size_multiple": 64,
        "epipole": "half-resolution homogeneous (x, y, w): w=1 finite, w=0 unit direction at infinity",
        "graphs": graphs,
    }
    if extra:
        manifest.update(extra)
    fd, tmp = tempfile.mkstemp(dir=out, suffix=".json.tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(manifest, fh, indent=2)
        fh.write("\n")
    os.chmod(tmp, 0o644)
    os.replace(tmp, out / "manifest.json")
    return manifest


def training_record(run: Path, checkpoint: Path) -> dict[str, Any]:
    """What the manifest says about a model we trained: data, steps, settings, last validation."""
    cfg = json.loads((run / "config.json").read_text()) if (run / "config.json").is_file() else {}
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    last_val: dict[str, Any] = {}
    metrics = run / "metrics.jsonl"
    if metrics.is_file():
        for line in metrics.read_text().splitlines():
            rec = json.loads(line)
            if rec.get("kind") == "val":
                last_val = rec
    return {
        "run": run.name,
        "data": cfg.get("data"),
        "steps": int(ck.get("step", 0)) if isinstance(ck, dict) else None,
        "config": cfg,
        "validation": last_val,
        "initialisation": "random" if not cfg.get("init") else cfg.get("init"),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cdsmvs.export", description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True, help="published or cdsmvs checkpoint")
    ap.add_argument("--out", required=True, help="output folder for the graphs and manifest.json")
    ap.add_argument("--temperature", type=float, default=DEFAULT_TEMPERATURE)
    ap.add_argument("--extra", default=None, help="JSON file merged into the manifest (training record)")
    ap.add_argument("--run", default=None, help="training run folder: record its config and metrics")
    a = ap.parse_args(argv)
    model = load_model(a.checkpoint)
    extra = json.loads(Path(a.extra).read_text()) if a.extra else {}
    if a.run:
        extra["training"] = training_record(Path(a.run), Path(a.checkpoint))
    m = export_all(
        model, a.out, checkpoint=os.path.basename(a.checkpoint), temperature=a.temperature, extra=extra
    )
    print(f"wrote {len(m['graphs'])} graphs and manifest.json to {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
