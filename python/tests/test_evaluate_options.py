"""`python -m cdsmvs.evaluate --precision`: the engine's option, refused for the PyTorch reference."""

from __future__ import annotations

import pytest

from cdsmvs import evaluate


def test_bf16_needs_the_engine(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        evaluate.main(["--checkpoint", "x.ckpt", "--synthetic", "y", "--precision", "bf16"])
    assert e.value.code == 2
    assert "--precision bf16 is the engine's" in capsys.readouterr().err

