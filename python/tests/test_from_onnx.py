"""Recovering a trainable checkpoint from a version-3 export: the synthetic-only weights as committed at
29e663c (format 3) come back as a network whose current export (format 4) is the one main shipped at
2a5b350, before and after the folded batch norms are calibrated. Reads both from git history; skips with a
reason where it is not available (a shallow clone, an export tarball)."""

from __future__ import annotations

import io
import subprocess
import tarfile
from pathlib import Path

import numpy as np
import pytest
import torch

from cdsmvs.export import export_all
from cdsmvs.from_onnx import calibrate_batchnorm, compare_exports, recover_state_dict
from cdsmvs.model import CDSMVSNet
from cdsmvs.pipeline import run_cascade

REPO = Path(__file__).resolve().parents[2]
V3_COMMIT = "29e663c"  # models/ in export format 3 (synth_v2)
V4_COMMIT = "2a5b350"  # the same weights re-exported in format 4


def _models_at(commit: str, out: Path) -> Path:
    try:
        blob = subprocess.run(
            ["git", "-C", str(REPO), "archive", commit, "models"], check=True, capture_output=True
        ).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"models/ at {commit} not available from git ({exc})")
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        tar.extractall(out, filter="data")
    return out / "models"


def test_recovered_v3_weights_export_to_the_shipped_v4_graphs(tmp_path: Path) -> None:
    v3 = _models_at(V3_COMMIT, tmp_path / "v3")
    v4 = _models_at(V4_COMMIT, tmp_path / "v4")
    sd, folded = recover_state_dict(v3)
    model = CDSMVSNet()
    model.load_state_dict(sd, strict=True)
    assert len(folded) == 43  # every batch norm that follows a convolution was folded into it
    export_all(model, tmp_path / "re", checkpoint="recovered", temperature=0.01)
    assert compare_exports(v4, tmp_path / "re") < 1e-6

    # Calibration gives the folded norms measured statistics and keeps the network's function.
    k = np.array([[60.0, 0, 32], [0, 60.0, 32], [0, 0, 1]])
    es = np.stack([np.eye(4)] * 3)
    es[1, 0, 3], es[2, 1, 3] = -0.1, 0.08
    imgs = torch.rand(3, 3, 64, 64, generator=torch.Generator().manual_seed(1))

    def run(m: CDSMVSNet, batch: int) -> None:
        run_cascade(m, imgs, np.stack([k] * 3), es, 1.0, 3.0, 2.0 / 192)

    calibrate_batchnorm(model, folded, [0], run)
    bn = dict(model.named_modules())[folded[0].rstrip(".")]
    assert isinstance(bn, torch.nn.BatchNorm2d | torch.nn.BatchNorm3d)
    assert not torch.allclose(bn.running_var, torch.ones_like(bn.running_var))
    export_all(model, tmp_path / "cal", checkpoint="calibrated", temperature=0.01)
    assert compare_exports(v4, tmp_path / "cal") < 1e-4


def test_other_export_versions_are_refused(tmp_path: Path) -> None:
    (tmp_path / "manifest.json").write_text('{"version": 4}')
    with pytest.raises(ValueError, match="version 4"):
        recover_state_dict(tmp_path)
