"""Writing the graphs and ``manifest.json`` (checksums, input and output shapes, training record)."""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path
from typing import Any

import onnx
import torch
import torch.nn as nn
from onnx import numpy_helper

from ..io import atomic_write_json
from ..model import DEFAULT_TEMPERATURE, CDSMVSNet
from .device_graphs import StageRegulariseGraph, StageVolumeGraph
from .fold import Folds, fusion_folds, ieee_fold
from .format import CHANNELS, DEVICE_GRAPHS, IR_VERSION, MANIFEST_VERSION, NDEPTHS, OPSET, RATIOS
from .graphs import (
    Conv0Graph,
    CostRestGraph,
    FeatureStemGraph,
    FeatureTailGraph,
    RefineResGraph,
    VisGraph,
)
from .weights import _export_constants, kernel_weights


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
    folds: Folds,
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
    # torch.onnx's Conv+BatchNorm fusion folds with torch's float32 sqrt, which is not correctly
    # rounded (and differs between builds and CPUs): the folds it made get their IEEE values.
    for init in proto.graph.initializer:
        if init.name.startswith("onnx::") and init.data_type == onnx.TensorProto.FLOAT:
            where = f"{path.name}: initializer {init.name}"
            init.raw_data = ieee_fold(numpy_helper.to_array(init).tobytes(), folds, where)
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
    folds = fusion_folds(model)
    h, w = 64, 80
    graphs: dict[str, dict[str, Any]] = {}

    def record(key: str, file: str) -> None:
        p = out / file
        graphs[key] = {"file": file, "sha256": _sha256(p), **_io_spec(p)}

    img = torch.rand(2, 3, h, w)
    epi = torch.tensor([[-500.0, 300.0, 1.0], [900.0, -40.0, 1.0]])
    stem = FeatureStemGraph(model, temperature)
    _export(
        stem,
        (img,),
        out / "feature_stem.onnx",
        ["image"],
        ["branch0", "branch1", "branch2"],
        {"image": {0: "N", 2: "H", 3: "W"}, **{f"branch{k}": {0: "N", 2: "H", 3: "W"} for k in range(3)}},
        folds,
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
        folds,
    )
    record("feature_tail", "feature_tail.onnx")
    for s in range(3):
        c, d = CHANNELS[s], NDEPTHS[s]
        hs, ws = 16, 24
        vol_axes = {0: "N", 2: "D", 3: "H", 4: "W"}
        img_axes = {0: "N", 2: "H", 3: "W"}
        name = f"stage{s + 1}_vis.onnx"
        _export(
            VisGraph(model, s),
            (torch.rand(3, 1, hs, ws) * 3, torch.rand(3, 1, hs, ws)),
            out / name,
            ["entropy", "ref_curvature"],
            ["vis"],
            {"entropy": img_axes, "ref_curvature": img_axes, "vis": img_axes},
            folds,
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
            folds,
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
            folds,
        )
        record(f"stage{s + 1}_cost_rest", name)
    refine_args = (
        torch.rand(1, 3, 2 * h, 2 * w),
        torch.rand(1, h, w) * 100 + 500,
        torch.tensor([[425.0, 931.0, 2.65]]),
    )
    for key, graph, output in (("refine_res", RefineResGraph(model), "res"),):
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
            folds,
        )
        record(key, f"{key}.onnx")

    _export_constants(kernel_weights(model, temperature), out / "kernel_weights.onnx")
    record("kernel_weights", "kernel_weights.onnx")
    _export_device_graphs(model, out, record, folds)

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
        "device_graphs": list(DEVICE_GRAPHS),
    }
    if extra:
        manifest.update(extra)
    atomic_write_json(out / "manifest.json", manifest)
    return manifest


def _export_device_graphs(model: CDSMVSNet, out: Path, record: Any, folds: Folds | None = None) -> None:
    """The device path's graphs per stage (see :mod:`.device_graphs`), after every other graph."""
    folds = fusion_folds(model) if folds is None else folds
    gen = torch.Generator().manual_seed(15)
    for s in range(3):
        c, d = CHANNELS[s], NDEPTHS[s]
        p, hs, ws = 2, 16, 24
        hyp = 500.0 + 10.0 * torch.rand(d, hs, ws, generator=gen)
        shift = [[1.0, 0.0, 0.0, 2.0], [0.0, 1.0, 0.0, 1.0], [0.0, 0.0, 1.0, 0.0]]
        warp = torch.tensor(shift).repeat(p, 1, 1)
        name = f"stage{s + 1}_volume"
        _export(
            StageVolumeGraph(model, s),
            (
                torch.randn(p, c, hs, ws, generator=gen),
                torch.rand(p, 1, hs, ws, generator=gen),
                torch.randn(p, c, hs, ws, generator=gen),
                warp,
                hyp,
            ),
            out / f"{name}.onnx",
            ["ref_feature", "ref_curvature", "src_feature", "warp", "hypotheses"],
            ["cost"],
            {
                "ref_feature": {0: "P", 2: "H", 3: "W"},
                "ref_curvature": {0: "P", 2: "H", 3: "W"},
                "src_feature": {0: "P", 2: "Hs", 3: "Ws"},
                "warp": {0: "P"},
                "hypotheses": {0: "D", 1: "H", 2: "W"},
                "cost": {2: "D", 3: "H", 4: "W"},
            },
            folds,
        )
        record(name, f"{name}.onnx")
        name = f"stage{s + 1}_regularise"
        _export(
            StageRegulariseGraph(model, s),
            (torch.randn(1, c, d, hs, ws, generator=gen), hyp),
            out / f"{name}.onnx",
            ["cost", "hypotheses"],
            ["depth", "confidence"],
            {
                "cost": {2: "D", 3: "H", 4: "W"},
                "hypotheses": {0: "D", 1: "H", 2: "W"},
                "depth": {1: "H", 2: "W"},
                "confidence": {1: "H", 2: "W"},
            },
            folds,
        )
        record(name, f"{name}.onnx")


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
