"""Run exported graphs with onnxruntime (Python), for checking the export against PyTorch."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort


class GraphSet:
    """The graphs of an export folder as onnxruntime sessions, keyed like the manifest."""

    def __init__(self, folder: str | Path, threads: int = 0) -> None:
        self.folder = Path(folder)
        self.manifest = json.loads((self.folder / "manifest.json").read_text())
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
        self.sessions = {
            key: ort.InferenceSession(
                str(self.folder / g["file"]), sess_options=opts, providers=["CPUExecutionProvider"]
            )
            for key, g in self.manifest["graphs"].items()
        }

    def run(self, key: str, **inputs: np.ndarray) -> list[np.ndarray]:
        feeds = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in inputs.items()}
        return self.sessions[key].run(None, feeds)
