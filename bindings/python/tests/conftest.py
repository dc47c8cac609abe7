"""Shared fixtures: the repository's example scene and models, and one `cdsmvs-run` of them."""

from __future__ import annotations

import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import cdsmvs_engine as ce

REPO = Path(__file__).resolve().parents[3]
EXAMPLE = REPO / "examples" / "synthetic"
MODELS = REPO / "models"
# The options of every comparison with the command (3 views at 320x256 keep the run short).
VIEWS = 3
SIZE = (320, 256)
DISP_THRESH = 0.5


def cdsmvs_run() -> Path:
    """The command built from this checkout (``make build``); ``CDSMVS_RUN`` overrides."""
    return Path(os.environ.get("CDSMVS_RUN", REPO / "target" / "release" / "cdsmvs-run"))


def read_pfm(path: Path) -> np.ndarray:
    """A PFM depth map (one channel, rows stored bottom to top) as written by the engine."""
    data = path.read_bytes()
    header, rest = data.split(b"\n", 1)
    assert header.strip() == b"Pf", f"{path}: not a one-channel PFM"
    dims, rest = rest.split(b"\n", 1)
    scale, raw = rest.split(b"\n", 1)
    w, h = (int(v) for v in dims.split())
    dtype = "<f4" if float(scale) < 0 else ">f4"
    return np.frombuffer(raw, dtype=dtype, count=w * h).reshape(h, w)[::-1].astype(np.float32)


@dataclass
class CliRun:
    depth_dir: Path
    ply: Path
    stderr: str


@pytest.fixture(scope="session")
def cli_run(tmp_path_factory: pytest.TempPathFactory) -> CliRun:
    """`cdsmvs-run` on the example: depth maps (PFM), the fused cloud and its `--sparse-out` model
    (`sparse/` beside them), default threads."""
    exe = cdsmvs_run()
    if not exe.is_file():
        pytest.fail(f"{exe} not found: build it first (`make build` or `cargo build --release`)")
    out = tmp_path_factory.mktemp("cli")
    cmd = [
        str(exe), str(EXAMPLE), "--models", str(MODELS), "--views", str(VIEWS),
        "--size", f"{SIZE[0]}x{SIZE[1]}", "--disp-thresh", str(DISP_THRESH),
        "--depth-dir", str(out / "depth"), "--out", str(out / "fused.ply"),
        "--sparse-out", str(out / "sparse"), "-q",
    ]  # fmt: skip
    env = dict(os.environ)
    ort = ce.find_onnxruntime()
    if ort:
        env["ORT_DYLIB_PATH"] = ort  # the library this module loads
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr
    return CliRun(out / "depth", out / "fused.ply", done.stderr)


@pytest.fixture(scope="session")
def scene() -> ce.Scene:
    return ce.Scene.open(EXAMPLE)


@pytest.fixture(scope="session")
def engine() -> ce.Engine:
    return ce.Engine(MODELS, views=VIEWS, size=SIZE)


@pytest.fixture(scope="session")
def estimates(engine: ce.Engine, scene: ce.Scene) -> list[ce.Estimate]:
    return [engine.estimate(scene, i) for i in range(len(scene))]
