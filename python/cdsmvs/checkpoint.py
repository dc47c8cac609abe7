"""Checkpoint loading without importing foreign code.

The published files are zip torch pickles whose ``config`` entry pickles a class of the authors'
training code. A restricted unpickler stands in a harmless placeholder for every class outside
``torch``/``collections``/``numpy`` scalars, so nothing foreign is imported or executed.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from .model import CDSMVSNet


class CheckpointError(ValueError):
    """A file that is not a usable CDS-MVSNet checkpoint."""


class _Placeholder:
    """Stands in for any class the checkpoint names that we do not trust."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args = args

    def __setstate__(self, state: Any) -> None:
        self.state = state


_ALLOWED_PREFIXES = ("torch", "collections", "numpy", "builtins", "_codecs")


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if module.split(".")[0] in _ALLOWED_PREFIXES:
            if module == "builtins" and name not in {"set", "frozenset", "dict", "list", "tuple", "slice"}:
                return _Placeholder
            return super().find_class(module, name)
        return type(name, (_Placeholder,), {"__module__": "cdsmvs.checkpoint.placeholder"})


class _PickleModule:
    """A ``pickle_module`` for ``torch.load`` that uses the restricted unpickler."""

    Unpickler = _RestrictedUnpickler
    load = staticmethod(pickle.load)
    __name__ = "cdsmvs_restricted_pickle"


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Return the network ``state_dict`` of a published or a cdsmvs checkpoint (prefix removed)."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: no such checkpoint file")
    if not zipfile.is_zipfile(p):
        raise CheckpointError(f"{p}: not a torch checkpoint (expected a zip torch pickle)")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=False, pickle_module=_PickleModule)
    except Exception as exc:  # torch raises many kinds of errors for corrupt files
        raise CheckpointError(f"{p}: could not be read as a torch checkpoint: {exc}") from exc
    if isinstance(obj, dict) and "state_dict" in obj:
        sd = obj["state_dict"]
    elif isinstance(obj, dict) and "model" in obj and isinstance(obj["model"], dict):
        sd = obj["model"]
    elif isinstance(obj, dict) and all(isinstance(v, torch.Tensor) for v in obj.values()):
        sd = obj
    else:
        raise CheckpointError(
            f"{p}: holds no state_dict (keys: {list(obj)[:8] if isinstance(obj, dict) else type(obj)})"
        )
    out: dict[str, torch.Tensor] = {}
    for k, v in sd.items():
        if not isinstance(v, torch.Tensor):
            raise CheckpointError(f"{p}: entry {k!r} is not a tensor")
        out[k[len("module.") :] if k.startswith("module.") else k] = v
    return out


def load_model(path: str | Path | None = None) -> CDSMVSNet:
    """Build the network and load ``path`` strictly (random initialisation when ``path`` is None)."""
    model = CDSMVSNet()
    if path is not None:
        sd = read_state_dict(path)
        try:
            model.load_state_dict(sd, strict=True)
        except RuntimeError as exc:
            raise CheckpointError(f"{path}: tensors do not match the CDS-MVSNet architecture: {exc}") from exc
    model.eval()
    return model


def save_checkpoint(path: str | Path, model: CDSMVSNet, **extra: Any) -> None:
    """Save our own checkpoint (plain dict of tensors and metadata), atomically."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    torch.save({"state_dict": model.state_dict(), **extra}, tmp)
    tmp.replace(p)
