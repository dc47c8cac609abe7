"""Train CDS-MVSNet on the CPU with the paper's losses.

``python -m cdsmvs.train --data DIR --out RUN [--seven-scenes DIR] [--resume]``

``--data``: synthetic (or other MVSNet training-layout) scenes; ``--seven-scenes``: the real 7-Scenes
frames (:class:`cdsmvs.data.SevenScenesDataset`, its training block only), drawn for a fraction
``--real-fraction`` of the batch samples; its validation block is then validated on as well.
``--photo-data``: a second folder of scenes (e.g. :mod:`cdsmvs.synth_photo`'s photographic ones), drawn
for a fraction ``--photo-fraction``. ``--unlabelled``: calibrated real scenes without depth (e.g.
``../shared/data/dtu_scan24``, :class:`cdsmvs.data.UnlabelledSceneDataset`), drawn for a fraction
``--unlabelled-fraction`` and trained on by the self-supervised losses of :mod:`cdsmvs.photometric`; the
rest of the samples come from ``--data``.
Sampling is a pure function of ``(seed, step)``, so a resumed run continues exactly where the
checkpoint left off (same next loss). Checkpoints and a JSON-lines metrics log go to ``RUN/``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .checkpoint import load_model, read_state_dict
from .losses import DLOSSW, cascade_loss, depth_metrics
from .model import CascadeConfig, CDSMVSNet
from .photometric import photometric_loss
from .pipeline import run_cascade


@dataclass
class TrainConfig:
    data: str
    out: str
    steps: int = 2000
    views: int = 3
    batch_size: int = 2
    crop: tuple[int, int] = (256, 192)  # W, H
    optimizer: str = "adam"
    lr: float = 1e-3
    weight_decay: float = 0.0
    momentum: float = 0.0  # the released SGD settings use none
    steps_per_epoch: int = 250
    lr_epochs: tuple[int, ...] = (5, 10, 15)
    ckpt_every: int = 200
    val_every: int = 500
    val_scenes: int = 2
    val_samples: int = 6
    seed: int = 0
    init: str | None = None
    threads: int = 0
    ndepths: tuple[int, int, int] = (48, 32, 8)
    ratios: tuple[float, float, float] = (4.0, 2.0, 1.0)
    numdepth: int = 192
    seven_scenes: str | None = None
    real_fraction: float = 0.5
    seven_scenes_size: tuple[int, int] = (320, 240)  # W, H the 640x480 frames are resized to
    seven_scenes_sizes: tuple[tuple[int, int], ...] = ()  # several: each training sample draws one
    real_val_samples: int = 8
    epoch_offset: int = 0  # fine-tuning: start the lr / temperature schedules at epoch 1 + this
    photo_data: str | None = None
    photo_fraction: float = 0.0
    pseudo_data: str | None = None  # scenes with pseudo ground truth (python -m cdsmvs.pseudo_labels)
    pseudo_fraction: float = 0.0
    keep_every: int = 0  # also keep RUN/stepN.ckpt every N steps (0: only last.ckpt)
    unlabelled: tuple[str, ...] = ()  # calibrated scene folders without depth (self-supervised)
    unlabelled_fraction: float = 0.0
    unlabelled_sizes: tuple[tuple[int, int], ...] = ()  # W, H each unlabelled sample is resized to
    stage_weights: tuple[float, float, float] = DLOSSW  # of the supervised terms, coarse to fine
    photometric_weight: float = 40.0
    smoothness_weight: float = 0.1


def temperature_at(epoch: int) -> float:
    """The released schedule: ``10^-((epoch-1)/2)`` for epochs 1-4, then 0.01."""
    if epoch <= 4:
        return float(10.0 ** (-(epoch - 1) / 2.0))
    return 0.01


def lr_at(cfg: TrainConfig, epoch: int) -> float:
    halvings = sum(1 for e in cfg.lr_epochs if epoch > e)
    return cfg.lr * (0.5**halvings)


def make_optimizer(cfg: TrainConfig, model: CDSMVSNet) -> torch.optim.Optimizer:
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(
            model.parameters(), lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay
        )
    if cfg.optimizer == "adam":
        return torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    raise ValueError(f"--optimizer must be sgd or adam, got {cfg.optimizer!r}")


def stack_samples(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Batch samples of equal size (tensors stacked, scalars listed)."""
    out: dict[str, Any] = {}
    for key in ("imgs", "intrinsics", "extrinsics", "depth_gt"):
        out[key] = torch.stack([torch.as_tensor(s[key]) for s in samples])
    for key in ("depth_min", "depth_max", "depth_interval"):
        out[key] = [float(s[key]) for s in samples]
    out["labelled"] = torch.tensor([bool(s.get("labelled", True)) for s in samples])
    return out


def _check_share(name: str, share: float, taken: float) -> float:
    """``share`` must fit beside the ``taken`` shares of the sets drawn before it; returns the new total."""
    if not 0.0 <= share <= 1.0 - taken + 1e-9:
        raise ValueError(
            f"{name} {share} must be in [0, 1 - {taken:g}]: the 7-Scenes, photo and pseudo-label shares "
            "given take the rest"
        )
    return taken + share


def _scene_folder(root: str, made_by: str, common: dict[str, Any]) -> Any:
    """A training folder of labelled scenes (``MVSNetTrainDataset``, random crops and sources)."""
    from .data import MVSNetTrainDataset

    path = Path(root)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: scene folder not found (make one with {made_by})")
    return MVSNetTrainDataset(path, random_crop=True, random_sources=True, **common)


class SceneUnion:
    """Several data sets drawn from as one (indices run through them in order)."""

    def __init__(self, sets: list[Any]) -> None:
        self.sets = sets

    def __len__(self) -> int:
        return sum(len(d) for d in self.sets)

    def __getitem__(self, index: int) -> Any:
        for d in self.sets:
            if index < len(d):
                return d[index]
            index -= len(d)
        raise IndexError(index)

    def set_epoch(self, epoch: int) -> None:
        for d in self.sets:
            d.set_epoch(epoch)


def forward_batch(
    model: CDSMVSNet, batch: dict[str, Any], cfg: TrainConfig, temperature: float, training: bool
) -> tuple[Any, torch.Tensor]:
    cascade = CascadeConfig(ndepths=cfg.ndepths, ratios=cfg.ratios, temperature=temperature)
    gt = batch["depth_gt"].to(torch.float32)
    res = run_cascade(
        model,
        batch["imgs"].to(torch.float32),
        batch["intrinsics"].numpy().astype(np.float64),
        batch["extrinsics"].numpy().astype(np.float64),
        batch["depth_min"],
        batch["depth_max"],
        batch["depth_interval"],
        cascade,
        training=training,
        gt_depth=gt if training else None,
    )
    return res, gt


class Trainer:
    def __init__(self, cfg: TrainConfig) -> None:
        from .data import (
            SEVEN_SCENES_TRAIN,
            SEVEN_SCENES_VAL,
            MVSNetTrainDataset,
            SevenScenesDataset,
            UnlabelledSceneDataset,
        )

        self.cfg = cfg
        if len(cfg.stage_weights) != 3 or min(cfg.stage_weights) < 0:
            raise ValueError(f"stage_weights must be three weights >= 0, got {cfg.stage_weights}")
        self.out = Path(cfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
        root = Path(cfg.data)
        if not root.is_dir():
            raise FileNotFoundError(
                f"{root}: training data folder not found (make one with python -m cdsmvs.synth)"
            )
        scenes = sorted(p.name for p in root.iterdir() if (p / "pair.txt").is_file())
        if len(scenes) < 1:
            raise ValueError(f"{cfg.data}: no training scenes found (folders with pair.txt)")
        nval = min(cfg.val_scenes, max(0, len(scenes) - 1))
        common = dict(num_views=cfg.views, numdepth=cfg.numdepth, crop=cfg.crop, seed=cfg.seed)
        self.train_set = MVSNetTrainDataset(
            root, scenes=scenes[: len(scenes) - nval], random_crop=True, random_sources=True, **common
        )
        self.val_set = MVSNetTrainDataset(root, scenes=scenes[-nval:], **common) if nval else None
        self.train_scenes = scenes[: len(scenes) - nval]
        self.val_scenes = scenes[-nval:] if nval else []
        self.real_set: SevenScenesDataset | None = None
        self.real_val_set: SevenScenesDataset | None = None
        if cfg.seven_scenes:
            if not 0.0 <= cfg.real_fraction <= 1.0:
                raise ValueError(f"real_fraction must be in [0, 1], got {cfg.real_fraction}")
            real = dict(common, size=tuple(cfg.seven_scenes_size))
            self.real_set = SevenScenesDataset(
                cfg.seven_scenes,
                frames=SEVEN_SCENES_TRAIN,
                random_crop=True,
                random_sources=True,
                sizes=[tuple(sz) for sz in cfg.seven_scenes_sizes] or None,
                **real,
            )
            if cfg.real_val_samples > 0:
                self.real_val_set = SevenScenesDataset(cfg.seven_scenes, frames=SEVEN_SCENES_VAL, **real)
        taken = cfg.real_fraction if cfg.seven_scenes else 0.0
        self.photo_set: MVSNetTrainDataset | None = None
        if cfg.photo_data:
            taken = _check_share("photo_fraction", cfg.photo_fraction, taken)
            self.photo_set = _scene_folder(cfg.photo_data, "python -m cdsmvs.synth_photo", common)
        self.pseudo_set: MVSNetTrainDataset | None = None
        if cfg.pseudo_data:
            taken = _check_share("pseudo_fraction", cfg.pseudo_fraction, taken)
            self.pseudo_set = _scene_folder(cfg.pseudo_data, "python -m cdsmvs.pseudo_labels", common)
        self.unlabelled_set: SceneUnion | None = None
        if cfg.unlabelled:
            _check_share("unlabelled_fraction", cfg.unlabelled_fraction, taken)
            sizes = [tuple(sz) for sz in cfg.unlabelled_sizes] or None
            self.unlabelled_set = SceneUnion(
                [
                    UnlabelledSceneDataset(root, random_crop=True, random_sources=True, sizes=sizes, **common)
                    for root in cfg.unlabelled
                ]
            )
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        self.model = CDSMVSNet()
        if cfg.init:
            self.model.load_state_dict(read_state_dict(cfg.init), strict=True)
        self.opt = make_optimizer(cfg, self.model)
        self.step = 0

    # -- checkpoints ------------------------------------------------------------------------------
    def checkpoint_path(self) -> Path:
        return self.out / "last.ckpt"

    def save(self) -> None:
        tmp = self.out / "last.ckpt.tmp"
        torch.save(
            {
                "state_dict": self.model.state_dict(),
                "optimizer": self.opt.state_dict(),
                "step": self.step,
                "config": asdict(self.cfg),
            },
            tmp,
        )
        os.replace(tmp, self.checkpoint_path())

    def resume(self) -> None:
        p = self.checkpoint_path()
        if not p.is_file():
            raise FileNotFoundError(f"{p}: nothing to resume (train without --resume first)")
        ck = torch.load(p, map_location="cpu", weights_only=False)
        self.model.load_state_dict(ck["state_dict"], strict=True)
        self.opt.load_state_dict(ck["optimizer"])
        self.step = int(ck["step"])

    # -- one step ---------------------------------------------------------------------------------
    def sample_for(self, step: int) -> dict[str, Any]:
        """The training batch of ``step``: a pure function of ``(seed, step)``."""
        rng = np.random.default_rng([self.cfg.seed, step])
        self.train_set.set_epoch(step)
        extras = (self.real_set, self.photo_set, self.pseudo_set, self.unlabelled_set)
        if all(extra is None for extra in extras):
            idx = rng.integers(0, len(self.train_set), size=self.cfg.batch_size)
            return stack_samples([self.train_set[int(i)] for i in idx])
        for extra in extras:
            if extra is not None:
                extra.set_epoch(step)
        samples = []
        for _ in range(self.cfg.batch_size):
            # one draw per sample picks the set: without photo data this is the older real/synthetic draw
            ds = self.dataset_for(rng.random())
            samples.append(ds[int(rng.integers(0, len(ds)))])
        return stack_samples(samples)

    def dataset_for(self, u: float) -> Any:
        """The set a sample comes from, for a uniform draw ``u``: 7-Scenes below ``real_fraction``, the
        photo scenes in the next ``photo_fraction``, then the pseudo-labelled scenes (``pseudo_fraction``),
        then the unlabelled ones (``unlabelled_fraction``), else ``--data``."""
        cfg = self.cfg
        edge = 0.0
        for share, ds in (
            (cfg.real_fraction, self.real_set),
            (cfg.photo_fraction, self.photo_set),
            (cfg.pseudo_fraction, self.pseudo_set),
            (cfg.unlabelled_fraction, self.unlabelled_set),
        ):
            if ds is None:
                continue
            edge += share
            if u < edge:
                return ds
        return self.train_set

    def train_step(self) -> dict[str, Any]:
        cfg = self.cfg
        epoch = 1 + cfg.epoch_offset + self.step // cfg.steps_per_epoch
        for g in self.opt.param_groups:
            g["lr"] = lr_at(cfg, epoch)
        self.model.train()
        sample = self.sample_for(self.step)
        res, gt = forward_batch(self.model, sample, cfg, temperature_at(epoch), training=True)
        terms = cascade_loss(res, gt, torch.tensor(sample["depth_interval"]), tuple(cfg.stage_weights))
        total = terms.total
        photo = None
        if self.unlabelled_set is not None:
            photo = photometric_loss(
                res,
                sample["imgs"].to(torch.float32),
                sample["intrinsics"].to(torch.float32),
                sample["extrinsics"].to(torch.float32),
                ~sample["labelled"],
                cfg.photometric_weight,
                cfg.smoothness_weight,
            )
            total = total + photo.total
        self.opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), 10.0)
        self.opt.step()
        self.step += 1
        metrics = depth_metrics(res.refined[0].detach(), gt[0], float(sample["depth_interval"][0]))
        record = {
            "step": self.step,
            "epoch": epoch,
            "loss": float(total.detach()),
            "depth": terms.depth,
            "feature": terms.feature,
            "curvature": terms.curvature,
            "refine": terms.refine,
            "abs_intervals": metrics.get("abs_intervals"),
        }
        if photo is not None:
            record["unlabelled"] = int((~sample["labelled"]).sum())
            record["photometric"] = photo.photometric
            record["smoothness"] = photo.smoothness
        return record

    def validate(self) -> dict[str, Any]:
        """Mean metrics per stage on the synthetic validation scenes (``stageN/...``, ``refined/...``)
        and, with 7-Scenes, on its validation block (the same keys prefixed ``seven_scenes/``)."""
        out: dict[str, Any] = {}
        if self.val_set is not None:
            out.update(self._validate_on(self.val_set, self.cfg.val_samples))
        if self.real_val_set is not None:
            real = self._validate_on(self.real_val_set, self.cfg.real_val_samples)
            out.update({f"seven_scenes/{k}": v for k, v in real.items()})
        return out

    def _validate_on(self, dataset: Any, samples: int) -> dict[str, float]:
        self.model.eval()
        agg: dict[str, list[float]] = {}
        n = min(samples, len(dataset))
        with torch.no_grad():
            for i in range(n):
                idx = i * len(dataset) // n
                sample = stack_samples([dataset[idx]])
                res, gt = forward_batch(self.model, sample, self.cfg, 0.01, training=False)
                gt = gt[0]
                iv = float(sample["depth_interval"][0])
                outs = [(f"stage{s + 1}", st.depth[0]) for s, st in enumerate(res.stages)]
                outs.append(("refined", res.refined[0]))
                for name, pred in outs:
                    g = (
                        gt
                        if pred.shape == gt.shape
                        else torch.nn.functional.interpolate(
                            gt.view(1, 1, *gt.shape), size=pred.shape, mode="nearest"
                        ).view(pred.shape)
                    )
                    for k, v in depth_metrics(pred, g, iv).items():
                        agg.setdefault(f"{name}/{k}", []).append(v)
        return {k: float(np.mean(v)) for k, v in agg.items()}

    def log(self, record: dict[str, Any]) -> None:
        with open(self.out / "metrics.jsonl", "a") as fh:
            fh.write(json.dumps(record) + "\n")

    def run(self, progress: bool = True) -> list[dict[str, Any]]:
        history = []
        t0 = time.perf_counter()
        start = self.step
        while self.step < self.cfg.steps:
            rec = self.train_step()
            rec["seconds"] = time.perf_counter() - t0
            history.append(rec)
            self.log({"kind": "train", **rec})
            if progress:
                done = self.step - start
                rate = done / max(rec["seconds"], 1e-9)
                eta = (self.cfg.steps - self.step) / max(rate, 1e-9)
                width = 30
                fill = int(width * self.step / self.cfg.steps)
                sys.stderr.write(
                    f"\r[{'#' * fill}{'.' * (width - fill)}] {self.step}/{self.cfg.steps} "
                    f"loss {rec['loss']:.3f} refined err {rec['abs_intervals'] or math.nan:.2f} iv "
                    f"{rate:.2f} it/s eta {eta / 60:.0f} min"
                )
                sys.stderr.flush()
            if self.step % self.cfg.ckpt_every == 0 or self.step == self.cfg.steps:
                self.save()
            if self.cfg.keep_every and self.step % self.cfg.keep_every == 0:
                torch.save(
                    {"state_dict": self.model.state_dict(), "step": self.step},
                    self.out / f"step{self.step}.ckpt",
                )
            if self.cfg.val_every and (self.step % self.cfg.val_every == 0 or self.step == self.cfg.steps):
                val = self.validate()
                if val:
                    self.log({"kind": "val", "step": self.step, **val})
        if progress:
            sys.stderr.write("\n")
        return history


def parse_wh(text: str) -> tuple[int, int]:
    w, h = (int(v) for v in text.lower().split("x"))
    if w % 64 or h % 64:
        raise argparse.ArgumentTypeError(f"{text}: both sides must be multiples of 64")
    return w, h


def parse_size(text: str) -> tuple[int, int]:
    w, h = (int(v) for v in text.lower().split("x"))
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"{text}: expected WxH")
    return w, h


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cdsmvs.train", description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="folder of MVSNet-layout training scenes")
    ap.add_argument("--out", required=True, help="run folder (checkpoints, metrics.jsonl)")
    ap.add_argument("--resume", action="store_true", help="continue from RUN/last.ckpt")
    ap.add_argument("--steps", type=int, default=TrainConfig.steps)
    ap.add_argument("--views", type=int, default=TrainConfig.views)
    ap.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    ap.add_argument("--crop", type=parse_wh, default=TrainConfig.crop, help="training crop WxH")
    ap.add_argument("--optimizer", choices=["adam", "sgd"], default=TrainConfig.optimizer)
    ap.add_argument("--lr", type=float, default=TrainConfig.lr)
    ap.add_argument("--weight-decay", type=float, default=TrainConfig.weight_decay)
    ap.add_argument("--momentum", type=float, default=TrainConfig.momentum, help="SGD momentum")
    ap.add_argument("--steps-per-epoch", type=int, default=TrainConfig.steps_per_epoch)
    ap.add_argument("--ckpt-every", type=int, default=TrainConfig.ckpt_every)
    ap.add_argument("--val-every", type=int, default=TrainConfig.val_every)
    ap.add_argument("--val-scenes", type=int, default=TrainConfig.val_scenes)
    ap.add_argument("--seed", type=int, default=TrainConfig.seed)
    ap.add_argument("--init", default=None, help="start from a checkpoint (fine-tuning)")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument(
        "--epoch-offset",
        type=int,
        default=0,
        help="start the lr and temperature schedules at epoch 1 + N (fine-tuning)",
    )
    ap.add_argument("--seven-scenes", default=None, help="7-Scenes folder (../shared/data/seven_scenes)")
    ap.add_argument(
        "--real-fraction",
        type=float,
        default=TrainConfig.real_fraction,
        help="share of batch samples drawn from --seven-scenes",
    )
    ap.add_argument(
        "--seven-scenes-size",
        type=parse_size,
        default=TrainConfig.seven_scenes_size,
        help="WxH the 7-Scenes frames are resized to before cropping (validation too)",
    )
    ap.add_argument(
        "--seven-scenes-sizes",
        type=lambda t: tuple(parse_size(x) for x in t.split(",")),
        default=(),
        help="comma-separated WxH: each 7-Scenes training sample is resized to one of them at random",
    )
    ap.add_argument("--photo-data", default=None, help="second scene folder (python -m cdsmvs.synth_photo)")
    ap.add_argument(
        "--photo-fraction", type=float, default=0.0, help="share of batch samples drawn from --photo-data"
    )
    ap.add_argument(
        "--pseudo-data",
        default=None,
        help="scene folder with pseudo ground truth (python -m cdsmvs.pseudo_labels)",
    )
    ap.add_argument(
        "--pseudo-fraction", type=float, default=0.0, help="share of batch samples drawn from --pseudo-data"
    )
    ap.add_argument(
        "--unlabelled",
        action="append",
        default=[],
        help="calibrated scene without depth (MVSNet layout, e.g. ../shared/data/dtu_scan24) for the "
        "self-supervised losses; repeat for several",
    )
    ap.add_argument(
        "--unlabelled-fraction", type=float, default=0.0, help="share of batch samples from --unlabelled"
    )
    ap.add_argument(
        "--unlabelled-sizes",
        type=lambda t: tuple(parse_size(x) for x in t.split(",")),
        default=(),
        help="comma-separated WxH: each unlabelled sample is resized to one of them at random",
    )
    ap.add_argument(
        "--stage-weights",
        type=lambda t: tuple(float(x) for x in t.split(",")),
        default=DLOSSW,
        help="weights of the three stages' supervised losses, coarse to fine (the paper's 0.5,1,2)",
    )
    ap.add_argument("--photometric-weight", type=float, default=TrainConfig.photometric_weight)
    ap.add_argument("--smoothness-weight", type=float, default=TrainConfig.smoothness_weight)
    ap.add_argument("--keep-every", type=int, default=0, help="also keep RUN/stepN.ckpt every N steps")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    a = ap.parse_args(argv)
    cfg = TrainConfig(
        data=a.data,
        out=a.out,
        steps=a.steps,
        views=a.views,
        batch_size=a.batch_size,
        crop=a.crop,
        optimizer=a.optimizer,
        lr=a.lr,
        weight_decay=a.weight_decay,
        momentum=a.momentum,
        steps_per_epoch=a.steps_per_epoch,
        ckpt_every=a.ckpt_every,
        val_every=a.val_every,
        val_scenes=a.val_scenes,
        seed=a.seed,
        init=a.init,
        threads=a.threads,
        seven_scenes=a.seven_scenes,
        real_fraction=a.real_fraction,
        seven_scenes_size=a.seven_scenes_size,
        seven_scenes_sizes=a.seven_scenes_sizes,
        epoch_offset=a.epoch_offset,
        photo_data=a.photo_data,
        photo_fraction=a.photo_fraction,
        keep_every=a.keep_every,
        pseudo_data=a.pseudo_data,
        pseudo_fraction=a.pseudo_fraction,
        unlabelled=tuple(a.unlabelled),
        unlabelled_fraction=a.unlabelled_fraction,
        unlabelled_sizes=a.unlabelled_sizes,
        stage_weights=a.stage_weights,
        photometric_weight=a.photometric_weight,
        smoothness_weight=a.smoothness_weight,
    )
    torch.manual_seed(cfg.seed)
    trainer = Trainer(cfg)
    if a.resume:
        trainer.resume()
        cfg_file = trainer.out / "config.json"
    else:
        cfg_file = trainer.out / "config.json"
    cfg_file.write_text(json.dumps(asdict(cfg), indent=2) + "\n")
    trainer.run(progress=not a.quiet)
    return 0


def load_trained(run: str | Path) -> CDSMVSNet:
    """The model of a run folder (``RUN/last.ckpt``)."""
    return load_model(Path(run) / "last.ckpt")


if __name__ == "__main__":
    raise SystemExit(main())
