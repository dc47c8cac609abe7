"""Tests for cdsmvs.average: weighted checkpoint averages."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from cdsmvs.average import average_state_dicts, main
from cdsmvs.checkpoint import read_state_dict


def _sd(v: float, n: int) -> dict[str, torch.Tensor]:
    return {
        "conv.weight": torch.full((2, 3), v),
        "bn.running_var": torch.full((2,), v * 2),
        "bn.num_batches_tracked": torch.tensor(n),
    }


def test_weighted_average_floats_and_first_integers() -> None:
    out = average_state_dicts([_sd(1.0, 7), _sd(5.0, 9)], [1.0, 3.0])  # weights normalised: 0.25, 0.75
    torch.testing.assert_close(out["conv.weight"], torch.full((2, 3), 4.0))
    torch.testing.assert_close(out["bn.running_var"], torch.full((2,), 8.0))
    assert int(out["bn.num_batches_tracked"]) == 7
    assert out["conv.weight"].dtype == torch.float32


def test_rejects_mismatches() -> None:
    with pytest.raises(ValueError, match="different tensors"):
        average_state_dicts([_sd(1.0, 1), {"conv.weight": torch.zeros(2, 3)}], [1.0, 1.0])
    bad = _sd(1.0, 1)
    bad["conv.weight"] = torch.zeros(3, 3)
    with pytest.raises(ValueError, match="shape"):
        average_state_dicts([_sd(1.0, 1), bad], [1.0, 1.0])
    with pytest.raises(ValueError, match="non-negative"):
        average_state_dicts([_sd(1.0, 1), _sd(2.0, 1)], [1.0, -1.0])
    with pytest.raises(ValueError, match="one weight"):
        average_state_dicts([_sd(1.0, 1)], [1.0, 1.0])


def test_cli_writes_loadable_checkpoint(tmp_path: Path) -> None:
    a, b = tmp_path / "a.ckpt", tmp_path / "b.ckpt"
    torch.save({"state_dict": _sd(2.0, 1), "step": 3}, a)
    torch.save({"state_dict": _sd(4.0, 1), "step": 5}, b)
    out = tmp_path / "avg.ckpt"
    assert main(["--out", str(out), f"{a}:0.5", f"{b}:1.5"]) == 0
    sd = read_state_dict(out)
    torch.testing.assert_close(sd["conv.weight"], torch.full((2, 3), 3.5))
    assert main(["--out", str(out), str(a), str(b)]) == 0  # equal weights by default
    torch.testing.assert_close(read_state_dict(out)["conv.weight"], torch.full((2, 3), 3.0))
