"""Shared test helpers: locating ../shared (skip when absent, fail under CI=true)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SHARED = (REPO / ".." / "shared").resolve()
OFFICIAL = SHARED / "weights" / "official" / "both_dtu_blended" / "cds_mvsnet.ckpt"


def require_shared(*parts: str) -> Path:
    """Path under ../shared; skips with a reason when missing (fails under CI=true)."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        msg = f"{p} is missing (tests read ../shared in place)"
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return p


@pytest.fixture(scope="session")
def official_ckpt() -> Path:
    return require_shared("weights", "official", "both_dtu_blended", "cds_mvsnet.ckpt")
