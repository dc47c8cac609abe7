"""Weighted average of checkpoints of the same network (weight-space interpolation).

Averaging a fine-tuned checkpoint with the one it started from keeps more of what the start knew
(here: the procedural synthetic scenes) while keeping part of what fine-tuning gained; averaging
neighbouring checkpoints of one run smooths out the step-to-step noise of batch-2 training.

``python -m cdsmvs.average --out X.ckpt A.ckpt:0.5 B.ckpt:0.5`` (weights default to equal, are
normalised to sum to 1). Float tensors, batch-norm running statistics included, are averaged;
integer tensors (``num_batches_tracked``) are taken from the first checkpoint.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from pathlib import Path

import torch

from .checkpoint import read_state_dict


def average_state_dicts(
    dicts: Sequence[dict[str, torch.Tensor]], weights: Sequence[float]
) -> dict[str, torch.Tensor]:
    """``sum_i w_i * dicts[i]`` per float tensor (``w`` normalised); all must have the same keys/shapes."""
    if not dicts or len(dicts) != len(weights):
        raise ValueError(
            f"need one weight per checkpoint, got {len(dicts)} checkpoints, {len(weights)} weights"
        )
    total = float(sum(weights))
    if total <= 0 or any(w < 0 for w in weights):
        raise ValueError(f"weights must be non-negative with a positive sum, got {list(weights)}")
    keys = set(dicts[0])
    for i, d in enumerate(dicts[1:], 1):
        if set(d) != keys:
            diff = sorted(keys.symmetric_difference(d))[:5]
            raise ValueError(f"checkpoint {i} has different tensors from checkpoint 0 (e.g. {diff})")
    out: dict[str, torch.Tensor] = {}
    for k, first in dicts[0].items():
        for i, d in enumerate(dicts[1:], 1):
            if d[k].shape != first.shape:
                raise ValueError(
                    f"{k}: shape {tuple(d[k].shape)} in checkpoint {i}, {tuple(first.shape)} in 0"
                )
        if not first.is_floating_point():
            out[k] = first.clone()
            continue
        acc = torch.zeros(first.shape, dtype=torch.float64)
        for d, w in zip(dicts, weights, strict=True):
            acc += d[k].double() * (w / total)
        out[k] = acc.to(first.dtype)
    return out


def _parse(spec: str) -> tuple[str, float]:
    path, sep, w = spec.rpartition(":")
    if sep and path and not os.path.exists(spec):
        return path, float(w)
    return spec, 1.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cdsmvs.average", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="checkpoint to write")
    ap.add_argument("--step", type=int, default=0, help="training step to record (e.g. the fine-tune's)")
    ap.add_argument("checkpoints", nargs="+", help="CKPT or CKPT:WEIGHT")
    a = ap.parse_args(argv)
    specs = [_parse(s) for s in a.checkpoints]
    try:
        avg = average_state_dicts([read_state_dict(p) for p, _ in specs], [w for _, w in specs])
    except (ValueError, OSError) as e:
        raise SystemExit(f"error: {e}") from e
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    torch.save({"state_dict": avg, "step": a.step, "averaged_from": [[p, w] for p, w in specs]}, tmp)
    tmp.replace(out)
    print(f"wrote {out} (average of {len(specs)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
