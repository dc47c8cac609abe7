"""The reference pipeline from the JPEGs reproduces the published model's depth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from conftest import require_shared

from cdsmvs.io import read_pfm
from cdsmvs.reference import main


def test_reference_pipeline_matches_fixture(tmp_path: Path) -> None:
    scene = require_shared("data", "dtu_scan24")
    fx = np.load(require_shared("fixtures", "official", "dtu_scan24_ref0_640x512_v5.npz"))
    ckpt = require_shared("weights", "official", "both_dtu_blended", "cds_mvsnet.ckpt")
    rc = main(
        [
            str(scene),
            "--out",
            str(tmp_path),
            "--size",
            "640x512",
            "--refs",
            "0,30",
            "--interval-scale",
            "1.06",
            "--checkpoint",
            str(ckpt),
            "--threads",
            "2",
        ]
    )
    assert rc == 0
    iv = float(fx["depth_values"][1] - fx["depth_values"][0])
    depth = read_pfm(tmp_path / "depth_est" / "00000000.pfm")
    err = np.abs(depth - fx["depth"]) / iv
    assert np.percentile(err, 99) <= 0.01 and np.percentile(err, 99.9) <= 0.05
    for s in (1, 2, 3):
        conf = read_pfm(tmp_path / "confidence" / f"00000000_stage{s}.pfm")
        assert np.percentile(np.abs(conf - fx[f"stage{s}_confidence"]), 99.9) <= 5e-3
    timings = json.loads((tmp_path / "timings.json").read_text())
    assert set(timings["seconds_per_view"]) == {"00000000", "00000030"}


def test_reference_rejects_missing_pair(tmp_path: Path) -> None:
    (tmp_path / "scene").mkdir()
    assert main([str(tmp_path / "scene"), "--out", str(tmp_path / "o")]) == 2
