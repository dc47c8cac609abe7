"""``python -m cdsmvs.export --checkpoint X --out DIR``: export a checkpoint for the engine."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from ..checkpoint import load_model
from ..model import DEFAULT_TEMPERATURE
from .writer import export_all, training_record


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m cdsmvs.export", description="Export the network to ONNX for the cdsmvs engine."
    )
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
