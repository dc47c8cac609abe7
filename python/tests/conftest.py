"""Shared test helpers: locating ../shared (skip when absent, fail under CI=true)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SHARED = (REPO / ".." / "shared").resolve()
OFFICIAL = SHARED / "weights" / "official" / "both_dtu_blended" / "cds_mvsnet.ckpt"


def require_path(path: Path, how: str) -> Path:
    """``path`` if it exists; else skips with a reason naming ``how`` to make it (fails under CI=true)."""
    if not path.exists():
        msg = f"{path} is missing ({how})"
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return path


def require_shared(*parts: str) -> Path:
    """Path under ../shared; skips with a reason when missing (fails under CI=true)."""
    return require_path(SHARED.joinpath(*parts), "tests read ../shared in place")


@pytest.fixture(scope="session")
def official_ckpt() -> Path:
    return require_shared("weights", "official", "both_dtu_blended", "cds_mvsnet.ckpt")
