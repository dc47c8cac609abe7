"""Training smoke test: the loss goes down, and resuming continues exactly."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from cdsmvs.losses import cascade_loss
from cdsmvs.synth import generate
from cdsmvs.train import TrainConfig, Trainer, forward_batch, temperature_at


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    generate(out, scenes=2, seed=3, size=(128, 128), views=4, workers=1, ss=1)
    return out


def config(data: Path, out: Path, steps: int) -> TrainConfig:
    return TrainConfig(
        data=str(data),
        out=str(out),
        steps=steps,
        crop=(128, 128),
        batch_size=1,
        ckpt_every=2,
        val_every=0,
        val_scenes=0,
        seed=5,
        lr=2e-3,
    )


def test_temperature_schedule() -> None:
    assert temperature_at(1) == 1.0
    assert temperature_at(3) == pytest.approx(0.1)
    assert temperature_at(5) == 0.01 and temperature_at(30) == 0.01


def test_loss_decreases_on_a_fixed_batch(tiny_data: Path, tmp_path: Path) -> None:
    torch.manual_seed(0)
    trainer = Trainer(config(tiny_data, tmp_path / "run", steps=12))
    batch = trainer.sample_for(0)

    def loss() -> float:
        trainer.model.train()
        with torch.no_grad():
            res, gt = forward_batch(trainer.model, batch, trainer.cfg, 1.0, training=True)
            return float(cascade_loss(res, gt, torch.tensor(batch["depth_interval"])).total)

    before = loss()
    # train on that batch only: the loss must go down
    trainer.sample_for = lambda step: batch  # type: ignore[method-assign]
    trainer.run(progress=False)
    after = loss()
    assert after < 0.8 * before, (before, after)
    assert (tmp_path / "run" / "last.ckpt").is_file()
    assert (tmp_path / "run" / "metrics.jsonl").read_text().count('"kind": "train"') == 12


def test_resume_continues_exactly(tiny_data: Path, tmp_path: Path) -> None:
    torch.manual_seed(0)
    straight = Trainer(config(tiny_data, tmp_path / "a", steps=4))
    hist = straight.run(progress=False)

    torch.manual_seed(0)
    first = Trainer(config(tiny_data, tmp_path / "b", steps=2))
    first.run(progress=False)
    torch.manual_seed(123)  # resuming must not depend on the global RNG
    resumed = Trainer(config(tiny_data, tmp_path / "b", steps=4))
    resumed.resume()
    assert resumed.step == 2
    rest = resumed.run(progress=False)
    assert [r["step"] for r in rest] == [3, 4]
    for a, b in zip(hist[2:], rest, strict=True):
        assert abs(a["loss"] - b["loss"]) <= 1e-6 * max(1.0, abs(a["loss"])), (a["loss"], b["loss"])


def test_stage_weights_are_three_non_negative_numbers(tiny_data: Path, tmp_path: Path) -> None:
    cfg = config(tiny_data, tmp_path / "run", steps=1)
    for bad in ((1.0, 2.0), (1.0, -1.0, 2.0)):
        cfg.stage_weights = bad  # type: ignore[assignment]
        with pytest.raises(ValueError, match="stage_weights"):
            Trainer(cfg)
