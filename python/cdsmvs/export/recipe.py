"""Where each initializer of the exported graphs comes from: ``models/recipe.json``.

``python -m cdsmvs.export.recipe --template models --out models/recipe.json``

The Rust engine's ``cdsmvs-run models get`` turns a published checkpoint into a model set without
torch by re-weighting the template's graphs (``models/``): every initializer is either a tensor of
the checkpoint's state_dict (``sd:NAME``) or one of the folded tensors of :func:`kernel_weights`
(``kw:NAME``), which the engine computes as that function does. This finds which, by exporting a
model whose every tensor is a distinct random value and matching each initializer's bytes.
Tensors that are equal by construction (the zero biases of convolutions without one) match
several names; any of them gives the same values, and the first in sorted order is recorded.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import tempfile
from pathlib import Path
from typing import Any

import onnx
import torch
from onnx import numpy_helper

from ..io import atomic_write_json
from ..model import CDSMVSNet
from .weights import kernel_weights
from .writer import export_all

FORMAT = "cdsmvs-recipe"
VERSION = 1


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def random_model(seed: int = 35) -> CDSMVSNet:
    """The network with every tensor a distinct random value (positive running variances)."""
    model = CDSMVSNet()
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, t in model.state_dict().items():
            if not t.is_floating_point():
                continue
            if name.endswith("running_var"):
                t.copy_(torch.rand(t.shape, generator=gen) + 0.5)
            else:
                t.copy_(torch.randn(t.shape, generator=gen) * 0.1)
    model.eval()
    return model


def build_recipe(template: Path, temperature: float) -> dict[str, Any]:
    model = random_model()
    pool: dict[bytes, list[str]] = {}
    for k, v in model.state_dict().items():
        if v.is_floating_point():
            pool.setdefault(v.detach().numpy().tobytes(), []).append(f"sd:{k}")
    for k, v in kernel_weights(model, temperature).items():
        pool.setdefault(v.numpy().tobytes(), []).append(f"kw:{k}")
    manifest = json.loads((template / "manifest.json").read_text())
    graphs: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        export_all(model, tmp, checkpoint="random", temperature=temperature)
        for key, g in manifest["graphs"].items():
            ours = onnx.load(str(Path(tmp) / g["file"])).graph.initializer
            theirs = onnx.load(str(template / g["file"])).graph.initializer
            names = [(i.name, list(i.dims)) for i in theirs]
            if names != [(i.name, list(i.dims)) for i in ours]:
                raise SystemExit(f"{g['file']}: the template's initializers differ from this exporter's")
            inits = []
            for i in ours:
                hits = sorted(pool.get(numpy_helper.to_array(i).tobytes(), []))
                if not hits:
                    raise SystemExit(
                        f"{g['file']}: initializer {i.name} is no tensor of the state_dict or kernel_weights"
                    )
                inits.append([i.name, hits[0]])
            graphs[key] = {
                "file": g["file"],
                "template_sha256": _sha256(template / g["file"]),
                "initializers": inits,
            }
    return {"format": FORMAT, "version": VERSION, "temperature": temperature, "graphs": graphs}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cdsmvs.export.recipe", description=__doc__.splitlines()[0])
    ap.add_argument("--template", default="models", help="the exported model set to re-weight")
    ap.add_argument("--out", default=None, help="output file (default TEMPLATE/recipe.json)")
    a = ap.parse_args(argv)
    template = Path(a.template)
    temperature = float(json.loads((template / "manifest.json").read_text())["temperature"])
    recipe = build_recipe(template, temperature)
    out = Path(a.out) if a.out else template / "recipe.json"
    atomic_write_json(out, recipe, indent=1)
    n = sum(len(g["initializers"]) for g in recipe["graphs"].values())
    print(f"wrote {out}: {n} initializers of {len(recipe['graphs'])} graphs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
