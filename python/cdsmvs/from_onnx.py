"""Recover a trainable checkpoint from an exported ONNX folder (``models/``), to fine-tune from it.

``python -m cdsmvs.from_onnx --models models --out runs/synth_v2/recovered.ckpt [--calibrate DIR ...]``

Reads exports of manifest version 3 (``models/`` up to the commit that dropped the per-pair graphs, e.g.
``git archive 29e663c models``): those keep every weight in ``feature.onnx``, ``stageN_vis.onnx``,
``stageN_reg.onnx`` and ``refine.onnx``, as named initializers except that each batch norm that follows a
convolution is folded into it (``W' = W * g / sqrt(v + eps)``, ``b' = beta - m * g / sqrt(v + eps)``).
Which initializer holds which parameter, and how, was found by exporting a probe model with random,
distinguishable parameters through that version's exporter and matching values (:func:`match_sources`);
the result ships as ``onnx_v3_params.json``. (Version 4 merges and folds the dynamic convolutions
further; reading it needs its own map.) A folded convolution comes back as ``W'`` with its batch norm
an identity plus ``b'``: the recovered model computes exactly what the graphs compute in eval mode, and
re-exporting it gives the same initializers (checked). Training puts batch norms in batch-statistics mode,
where an identity norm would change the network, so :func:`calibrate_batchnorm` then measures each such
norm's input statistics ``(mu, var)`` on real training samples and sets ``running = (mu, var)``,
``weight = sqrt(var + eps)``, ``bias = b' + mu``: the same function in eval mode, and in train mode the
same up to the difference between batch and measured statistics.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
import torch.nn as nn
from onnx import numpy_helper

from .model import CDSMVSNet

# Graph files that between them hold every parameter (the others hold rearranged copies).
SOURCE_GRAPHS = (
    "feature.onnx",
    "stage1_vis.onnx",
    "stage2_vis.onnx",
    "stage3_vis.onnx",
    "stage1_reg.onnx",
    "stage2_reg.onnx",
    "stage3_reg.onnx",
    "refine.onnx",
)
_BN_TYPES = (nn.BatchNorm2d, nn.BatchNorm3d)


@dataclass(frozen=True)
class _Source:
    file: str
    init: str
    kind: str  # "eq" (copied) or "fold" (conv weight with its batch norm folded in)
    bn: str = ""  # fold: the batch norm's state-dict prefix
    bias: str = ""  # fold: the initializer holding the folded bias


def _initializers(path: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Initializers by name, and conv weight initializer -> its bias initializer."""
    proto = onnx.load(str(path))
    inits = {i.name: numpy_helper.to_array(i).astype(np.float64) for i in proto.graph.initializer}
    bias_of = {n.input[1]: n.input[2] for n in proto.graph.node if n.op_type == "Conv" and len(n.input) >= 3}
    return inits, bias_of


def _probe_model(seed: int = 12345) -> CDSMVSNet:
    """A model whose parameters (batch-norm statistics included) are random and distinct."""
    gen = torch.Generator().manual_seed(seed)
    model = CDSMVSNet()
    with torch.no_grad():
        for mod in model.modules():
            if isinstance(mod, _BN_TYPES):
                mod.weight.copy_(torch.rand(mod.weight.shape, generator=gen) + 0.5)
                mod.bias.copy_(torch.randn(mod.bias.shape, generator=gen))
                mod.running_mean.copy_(torch.randn(mod.running_mean.shape, generator=gen))
                mod.running_var.copy_(torch.rand(mod.running_var.shape, generator=gen) * 1.5 + 0.5)
            else:
                for name, p in mod.named_parameters(recurse=False):
                    p.copy_(torch.randn(p.shape, generator=gen) * (0.5 if "bias" in name else 0.2))
    return model


def _bn_scales(sd: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out = {}
    for k in sd:
        if k.endswith("running_var"):
            pre = k[: -len("running_var")]
            out[pre] = sd[pre + "weight"] / np.sqrt(sd[pre + "running_var"] + 1e-5)
    return out


def match_sources(probe_sd: dict[str, np.ndarray], probe_dir: Path) -> dict[str, _Source]:
    """Where each probe parameter appears in the probe export (first graph of SOURCE_GRAPHS wins)."""
    scales = _bn_scales(probe_sd)
    found: dict[str, _Source] = {}
    for file in SOURCE_GRAPHS:
        inits, bias_of = _initializers(probe_dir / file)
        for name, arr in inits.items():
            for key, val in probe_sd.items():
                if key in found or val.shape != arr.shape:
                    continue
                if np.allclose(val, arr, rtol=1e-6, atol=1e-7):
                    found[key] = _Source(file, name, "eq")
                    break
                if val.ndim >= 2 and name in bias_of:
                    ratio = arr / np.where(val == 0, np.nan, val)
                    per = np.nanmean(ratio.reshape(val.shape[0], -1), axis=1)
                    conv = key.rsplit(".", 1)[0]  # "...conv0.conv" or "...att_weights.0"
                    for bn in _bn_candidates(conv):
                        if bn in scales and scales[bn].shape == per.shape and np.allclose(per, scales[bn]):
                            found[key] = _Source(file, name, "fold", bn=bn, bias=bias_of[name])
                            break
                    if key in found:
                        break
    return found


def _bn_candidates(conv: str) -> list[str]:
    """State-dict prefixes of the batch norm that may follow convolution module ``conv``."""
    parent, last = conv.rsplit(".", 1)
    out = []
    if last == "conv":
        out.append(parent + ".bn.")
    if last.isdigit():
        out.append(f"{parent}.{int(last) + 1}.")
    return out


V3_MAP = Path(__file__).with_name("onnx_v3_params.json")


def recover_state_dict(models: str | Path) -> tuple[dict[str, torch.Tensor], list[str]]:
    """The state dict of a version-3 export folder, and the prefixes of the batch norms that were folded."""
    folder = Path(models)
    manifest = json.loads((folder / "manifest.json").read_text())
    version = manifest.get("version")
    if version != 3:
        raise ValueError(
            f"{folder}: export format version {version}; from_onnx reads version 3 exports "
            "(e.g. `git archive 29e663c models`)"
        )
    sources = {k: _Source(**v) for k, v in json.loads(V3_MAP.read_text()).items()}
    probe_sd = {k: v.detach().double().numpy() for k, v in CDSMVSNet().state_dict().items()}
    target = {f: _initializers(folder / f)[0] for f in SOURCE_GRAPHS}
    out: dict[str, torch.Tensor] = {}
    folded: list[str] = []
    for key, src in sources.items():
        if src.init not in target[src.file]:
            raise ValueError(f"{folder / src.file}: no initializer {src.init!r} (another export version?)")
        arr = target[src.file][src.init]
        if arr.shape != probe_sd[key].shape:
            want = probe_sd[key].shape
            raise ValueError(f"{folder / src.file}: {src.init} has shape {arr.shape}, want {want}")
        out[key] = torch.from_numpy(arr.astype(np.float32))
        if src.kind == "fold":
            bias = target[src.file][src.bias].astype(np.float32)
            out[src.bn + "weight"] = torch.ones(bias.shape)
            out[src.bn + "bias"] = torch.from_numpy(bias)
            out[src.bn + "running_mean"] = torch.zeros(bias.shape)
            out[src.bn + "running_var"] = torch.full(bias.shape, 1.0 - 1e-5)
            folded.append(src.bn)
    for key, val in CDSMVSNet().state_dict().items():
        if key.endswith("num_batches_tracked"):
            out[key] = torch.zeros_like(val)
    missing = sorted(set(probe_sd) - set(out))
    if missing:
        raise ValueError(f"{folder}: could not recover {len(missing)} tensors, e.g. {missing[:5]}")
    return out, sorted(set(folded))


def compare_exports(a: str | Path, b: str | Path) -> float:
    """Largest relative difference between the initializers of two export folders' graphs."""
    worst = 0.0
    for file in sorted(p.name for p in Path(a).glob("*.onnx")):
        ia, _ = _initializers(Path(a) / file)
        ib, _ = _initializers(Path(b) / file)
        if set(ia) != set(ib):
            raise ValueError(f"{file}: the two exports have different initializers")
        for name, x in ia.items():
            y = ib[name]
            if x.shape != y.shape:
                raise ValueError(f"{file}: {name} shapes {x.shape} vs {y.shape}")
            if x.size:
                worst = max(worst, float(np.max(np.abs(x - y)) / max(1e-6, float(np.max(np.abs(x))))))
    return worst


@torch.no_grad()
def calibrate_batchnorm(model: CDSMVSNet, prefixes: Iterable[str], batches: Iterable[Any], run: Any) -> None:
    """Give the folded batch norms (``prefixes``, identity + bias) their measured input statistics.

    ``run(model, batch)`` runs the model on one batch in eval mode. Afterwards eval-mode outputs are
    unchanged and train-mode batch statistics reproduce them on data like the calibration batches.
    """
    mods = dict(model.named_modules())
    wanted = {p.rstrip("."): mods[p.rstrip(".")] for p in prefixes}
    sums: dict[str, list[torch.Tensor]] = {}
    hooks = []
    for name, mod in wanted.items():

        def hook(m: nn.Module, inp: tuple[torch.Tensor, ...], out: torch.Tensor, name: str = name) -> None:
            x = inp[0].double()
            dims = [d for d in range(x.dim()) if d != 1]
            n = x.numel() / x.shape[1]
            s = sums.setdefault(name, [torch.zeros(x.shape[1], dtype=torch.float64)] * 2 + [torch.zeros(())])
            sums[name] = [s[0] + x.sum(dims), s[1] + (x * x).sum(dims), s[2] + n]

        hooks.append(mod.register_forward_hook(hook))
    model.eval()
    try:
        for batch in batches:
            run(model, batch)
    finally:
        for h in hooks:
            h.remove()
    for name, mod in wanted.items():
        if name not in sums:
            raise ValueError(f"calibration never ran batch norm {name}")
        s1, s2, n = sums[name]
        mu = s1 / n
        var = (s2 / n - mu * mu).clamp(min=1e-8)
        eps = mod.eps
        assert isinstance(mod, _BN_TYPES)
        identity = torch.allclose(mod.weight.double(), torch.ones_like(mu)) and torch.all(
            mod.running_mean == 0
        )
        if not identity:
            raise ValueError(f"{name}: not an identity batch norm from recover_state_dict")
        mod.running_mean.copy_(mu.float())
        mod.running_var.copy_(var.float())
        mod.weight.copy_(torch.sqrt(var + eps).float())
        mod.bias.copy_((mod.bias.double() + mu).float())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cdsmvs.from_onnx", description=__doc__.splitlines()[0])
    ap.add_argument("--models", required=True, help="export folder (manifest.json + graphs)")
    ap.add_argument("--out", required=True, help="checkpoint to write (state_dict, step, source)")
    ap.add_argument("--calibrate", type=Path, default=None, help="synthetic scenes for batch-norm stats")
    ap.add_argument("--seven-scenes", type=Path, default=None, help="also calibrate on 7-Scenes training")
    ap.add_argument("--samples", type=int, default=16, help="calibration samples per data set")
    ap.add_argument("--crop", default="192x128", help="calibration crop WxH")
    ap.add_argument("--threads", type=int, default=0)
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    sd, folded = recover_state_dict(a.models)
    model = CDSMVSNet()
    model.load_state_dict(sd, strict=True)
    print(f"recovered {len(sd)} tensors ({len(folded)} folded batch norms)")
    if a.calibrate is not None or a.seven_scenes is not None:
        from .data import SEVEN_SCENES_TRAIN, MVSNetTrainDataset, SevenScenesDataset
        from .train import TrainConfig, forward_batch, stack_samples

        w, h = (int(v) for v in a.crop.lower().split("x"))
        cfg = TrainConfig(data="", out="", crop=(w, h))
        sets: list[Any] = []
        if a.calibrate is not None:
            sets.append(MVSNetTrainDataset(a.calibrate, num_views=3, crop=(w, h), random_crop=True, seed=1))
        if a.seven_scenes is not None:
            sets.append(
                SevenScenesDataset(
                    a.seven_scenes, frames=SEVEN_SCENES_TRAIN, crop=(w, h), random_crop=True, seed=1
                )
            )
        batches = [stack_samples([ds[i * len(ds) // a.samples]]) for ds in sets for i in range(a.samples)]
        calibrate_batchnorm(
            model, folded, batches, lambda m, b: forward_batch(m, b, cfg, 0.01, training=False)
        )
        print(f"calibrated {len(folded)} batch norms on {len(batches)} samples")
    source = json.loads((Path(a.models) / "manifest.json").read_text()).get("training", {})
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {"state_dict": model.state_dict(), "step": int(source.get("steps") or 0), "recovered_from": a.models},
        a.out,
    )
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
