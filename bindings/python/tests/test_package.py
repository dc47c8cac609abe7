"""The package beside the PyTorch `cdsmvs` package, its logging switch and its stubs."""

from __future__ import annotations

import importlib.util
import inspect
from pathlib import Path

import pytest

import cdsmvs_engine as ce
from conftest import EXAMPLE


def test_importable_next_to_the_pytorch_package():
    if importlib.util.find_spec("cdsmvs") is None:
        pytest.skip("the cdsmvs PyTorch package is not installed in this environment")
    import cdsmvs

    assert Path(cdsmvs.__file__).parent != Path(ce.__file__).parent
    assert not hasattr(cdsmvs, "Engine") and ce.Engine.__module__ == "cdsmvs_engine"


def test_stubs_and_marker_ship_with_the_module():
    here = Path(ce.__file__).parent
    assert (here / "py.typed").is_file() and (here / "_native.pyi").is_file()
    stub = (here / "_native.pyi").read_text()
    for name in ce.__all__:
        # Functions written in Python (find_onnxruntime, get_models) carry their types in their source.
        if inspect.isfunction(getattr(ce, name)):
            continue
        if not name.endswith("Error") and name != "Error":
            assert name in stub, f"{name} has no stub"


def test_enable_logging(capfd):
    with pytest.raises(ce.InvalidOptionError, match="not a log filter"):
        ce.enable_logging("info,,[")
    ce.enable_logging("cdsmvs=info")
    ce.Scene.open(EXAMPLE)
    assert "opening scene" in capfd.readouterr().err
