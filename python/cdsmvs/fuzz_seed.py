"""Seeds for the checkpoint reader's fuzz targets (``tests/fuzz-corpus/checkpoint`` and ``pickle``).

``python -m cdsmvs.fuzz_seed``

A small checkpoint of our own making, saved the way the authors save theirs: ``torch.save`` of
``{arch, epoch, state_dict, monitor_best, config}`` with ``module.``-prefixed keys (DataParallel), a
``config`` object of a class ``parse_config.ConfigParser`` holding a ``pathlib`` path, and the
tensors of a few layers of a randomly initialised CDS-MVSNet (float32 weights and the batch norms'
int64 ``num_batches_tracked``), so the seed is a few tens of kilobytes and nothing of the
published weights is in it.
"""

from __future__ import annotations

import collections
import io
import sys
import types
import zipfile
from pathlib import Path, PosixPath

import torch

from .model import CDSMVSNet

KEEP = ("feature.conv00.", "stage_net.vis.0.", "refine_network.conv1.", "refine_network.res.")


def _config_class() -> type:
    """A class named like the authors' ``parse_config.ConfigParser`` (registered for pickling)."""
    mod = types.ModuleType("parse_config")

    class ConfigParser:
        def __init__(self) -> None:
            self._config = {
                "name": "cdsmvs-fuzz-seed",
                "arch": {"type": "CDSMVSNet"},
                "ratios": [4.0, 2.0, 1.0],
            }
            self._save_dir = PosixPath("saved/models/seed")
            self.log_levels = {0: 30, 1: 20, 2: 10}

    ConfigParser.__module__ = "parse_config"
    ConfigParser.__qualname__ = "ConfigParser"
    mod.ConfigParser = ConfigParser  # type: ignore[attr-defined]
    sys.modules["parse_config"] = mod
    return ConfigParser


def seed_checkpoint(seed: int = 35) -> bytes:
    torch.manual_seed(seed)
    sd = CDSMVSNet().state_dict()
    state = collections.OrderedDict((f"module.{k}", v.clone()) for k, v in sd.items() if k.startswith(KEEP))
    obj = {
        "arch": "DataParallel",
        "epoch": 3,
        "state_dict": state,
        "monitor_best": 0,
        "config": _config_class()(),
    }
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def main() -> int:
    out = Path(__file__).resolve().parents[2] / "tests" / "fuzz-corpus"
    data = seed_checkpoint()
    (out / "checkpoint").mkdir(parents=True, exist_ok=True)
    (out / "checkpoint" / "seed.torch").write_bytes(data)
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        pkl = next(n for n in z.namelist() if n.endswith("/data.pkl"))
        (out / "pickle").mkdir(parents=True, exist_ok=True)
        (out / "pickle" / "seed.pkl").write_bytes(z.read(pkl))
    print(f"wrote {out / 'checkpoint' / 'seed.torch'} ({len(data)} bytes) and pickle/seed.pkl")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
