"""The weights of the engine's native kernels, exported as the outputs of a graph without inputs."""

from __future__ import annotations

import os
from pathlib import Path

import onnx
import torch

from ..model import CDSMVSNet, DynamicConv
from .fold import bn_fold
from .format import IR_VERSION, OPSET
from .graphs import CostRestGraph, FastDynamicConv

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
        scale, shift = bn_fold(reg.conv0.bn)
        out[f"stage{s + 1}.conv0.weight"] = reg.conv0.conv.weight * scale.view(-1, 1, 1, 1, 1)
        out[f"stage{s + 1}.conv0.bias"] = shift
        for k in (1, 2, 3, 4, 5, 6, 7, 9):
            layer = getattr(reg, f"conv{k}")
            scale, shift = bn_fold(layer.bn)
            # ConvTranspose3d weights are [in, out, kd, kh, kw]: the scale runs along dim 1.
            view = (1, -1, 1, 1, 1) if k in (7, 9) else (-1, 1, 1, 1, 1)
            out[f"stage{s + 1}.conv{k}.weight"] = layer.conv.weight * scale.view(*view)
            out[f"stage{s + 1}.conv{k}.bias"] = shift
        out[f"stage{s + 1}.head"] = CostRestGraph(model, s).head
        vis = model.stage_net.vis[s]
        for k in range(3):
            scale, shift = bn_fold(vis[k].bn)
            out[f"stage{s + 1}.vis{k}.weight"] = vis[k].conv.weight * scale.view(-1, 1, 1, 1)
            out[f"stage{s + 1}.vis{k}.bias"] = shift
        out[f"stage{s + 1}.vis3.weight"] = vis[3].weight
        out[f"stage{s + 1}.vis3.bias"] = vis[3].bias
    r = model.refine_network
    for name, layer in (("conv0", r.conv0), ("conv1", r.conv1), ("conv2", r.conv2), ("conv3", r.conv3)):
        scale, shift = bn_fold(layer.bn)
        out[f"refine.{name}.weight"] = layer.conv.weight * scale.view(-1, 1, 1, 1)
        out[f"refine.{name}.bias"] = shift
    scale, shift = bn_fold(r.bn)
    out["refine.deconv.weight"] = r.deconv.weight * scale.view(1, -1, 1, 1)
    out["refine.deconv.bias"] = shift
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
