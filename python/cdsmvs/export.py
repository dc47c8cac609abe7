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

from .checkpoint import load_model
from .model import DEFAULT_TEMPERATURE, CDSMVSNet, depth_and_confidence

OPSET = 17
# onnxruntime 1.31 reads IR versions up to 11; the onnx package may write newer ones.
IR_VERSION = 8
MANIFEST_VERSION = 1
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
    torch.set_grad_enabled(False)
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
    _export(
        RefineGraph(model),
        (
            torch.rand(1, 3, 2 * h, 2 * w),
            torch.rand(1, h, w) * 100 + 500,
            torch.tensor([[425.0, 931.0, 2.65]]),
        ),
        out / "refine.onnx",
        ["image", "depth", "depth_range"],
        ["refined"],
        {
            "image": {0: "N", 2: "H", 3: "W"},
            "depth": {0: "N", 1: "Hh", 2: "Wh"},
            "depth_range": {0: "N"},
            "refined": {0: "N", 1: "H", 2: "W"},
        },
    )
    record("refine", "refine.onnx")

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
