"""Where ONNX Runtime is: the engine loads ``libonnxruntime`` at run time (it is not linked in)."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

ORT_VERSION = "1.31.1"


def _library_names() -> list[str]:
    if sys.platform == "darwin":
        return [f"libonnxruntime.{ORT_VERSION}.dylib", "libonnxruntime.dylib"]
    if sys.platform == "win32":
        return ["onnxruntime.dll"]
    return [f"libonnxruntime.so.{ORT_VERSION}", "libonnxruntime.so.1", "libonnxruntime.so"]


def find_onnxruntime() -> str | None:
    """The ONNX Runtime library the engine loads when ``Engine(ort_library=...)`` is not given:
    ``ORT_DYLIB_PATH`` when set, else the library inside the ``onnxruntime`` wheel installed in
    this interpreter (found without importing it), else ``None`` (the engine then searches the
    system's library folders and says what to install when that fails)."""
    env = os.environ.get("ORT_DYLIB_PATH")
    if env:
        return env
    try:
        spec = importlib.util.find_spec("onnxruntime")
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.submodule_search_locations:
        return None
    for location in spec.submodule_search_locations:
        capi = Path(location) / "capi"
        for name in _library_names():
            if (capi / name).is_file():
                return str(capi / name)
        found = sorted(capi.glob("libonnxruntime.so.*")) if capi.is_dir() else []
        if found:
            return str(found[0])
    return None
