"""The Rust engine end to end: all 49 DTU views into one cloud that a standard PLY reader opens,
and the engine's depth from the JPEGs against the PyTorch reference's."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
from conftest import REPO, require_path, require_shared
from plyfile import PlyData

from cdsmvs.io import read_pfm
from cdsmvs.reference import main as reference_main

EXE = REPO / "target" / "release" / "cdsmvs-run"
OFFICIAL_MODELS = REPO / "build" / "official"


def test_all_dtu_views_fuse_into_a_readable_cloud(tmp_path: Path) -> None:
    scene = require_shared("data", "dtu_scan24")
    require_path(EXE, "cargo build --release")
    require_path(OFFICIAL_MODELS / "manifest.json", "make official-models")
    out = tmp_path / "scan24.ply"
    subprocess.run(
        [
            str(EXE),
            str(scene),
            "--models",
            str(OFFICIAL_MODELS),
            "--max-size",
            "640",
            "--interval-scale",
            "1.06",
            "--out",
            str(out),
            "-q",
        ],
        check=True,
    )
    ply = PlyData.read(str(out))
    v = ply["vertex"]
    names = [p.name for p in v.properties]
    assert names == ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"]
    n = v.count
    # 49 views of 640x448 (14 M pixels): a plausible fused cloud has hundreds of thousands of points
    assert 100_000 < n < 14_000_000, n
    xyz = np.stack([v["x"], v["y"], v["z"]], axis=1)
    assert np.isfinite(xyz).all()
    # DTU's model town lies within a few hundred millimetres of the world origin
    assert np.percentile(np.abs(xyz), 99) < 1000


def test_engine_from_jpegs_matches_reference(tmp_path: Path) -> None:
    scene = require_shared("data", "dtu_scan24")
    ckpt = require_shared("weights", "official", "both_dtu_blended", "cds_mvsnet.ckpt")
    require_path(EXE, "cargo build --release")
    require_path(OFFICIAL_MODELS / "manifest.json", "make official-models")
    refs = "0,30"
    run = subprocess.run(
        [
            str(EXE),
            str(scene),
            "--models",
            str(OFFICIAL_MODELS),
            "--size",
            "640x512",
            "--interval-scale",
            "1.06",
            "--refs",
            refs,
            "--depth-dir",
            str(tmp_path / "rust"),
            "--out",
            str(tmp_path / "x.ply"),
            "-q",
        ],
        capture_output=True,
        text=True,
    )
    # Views 0 and 30 of scan24 barely overlap: the fused cloud may be empty, which is an error
    # (issue 34), but the depth maps this test compares are written before fusion.
    assert run.returncode == 0 or "the fused cloud has no point" in run.stderr, run.stderr
    assert (
        reference_main(
            [
                str(scene),
                "--out",
                str(tmp_path / "torch"),
                "--size",
                "640x512",
                "--refs",
                refs,
                "--interval-scale",
                "1.06",
                "--checkpoint",
                str(ckpt),
            ]
        )
        == 0
    )
    interval = 2.65
    for r in (0, 30):
        ours = read_pfm(tmp_path / "rust" / f"{r:08d}.pfm")
        theirs = read_pfm(tmp_path / "torch" / "depth_est" / f"{r:08d}.pfm")
        err = np.abs(ours - theirs) / interval
        print(f"ref {r}: p99 {np.percentile(err, 99):.5f} p99.9 {np.percentile(err, 99.9):.5f} intervals")
        assert np.percentile(err, 99) <= 0.1
        assert np.percentile(err, 99.9) <= 0.5
