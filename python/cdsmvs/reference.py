"""The whole CDS-MVSNet pipeline in PyTorch on an MVSNet-layout scene (the engine's reference).

``python -m cdsmvs.reference SCENE --out DIR [--views 5 --size WxH --checkpoint X]``

Writes per reference view ``DIR/depth_est/%08d.pfm`` (refined depth), ``DIR/confidence/%08d_stage{1,2,3}.pfm``
and ``DIR/timings.json`` (seconds per view and the settings used).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .checkpoint import load_model
from .io import atomic_write_json, base_depth_range, load_image, read_cam, read_pair, resize_image, write_pfm
from .model import DEFAULT_TEMPERATURE, CascadeConfig, CDSMVSNet
from .pipeline import CascadeResult, run_cascade

DEFAULT_CHECKPOINT = (
    Path(__file__).resolve().parents[2] / "../shared/weights/official/both_dtu_blended/cds_mvsnet.ckpt"
)


@dataclass
class ViewInputs:
    images: torch.Tensor  # [V,3,H,W]
    intrinsics: np.ndarray  # [V,3,3]
    extrinsics: np.ndarray  # [V,4,4]
    depth_min: float
    depth_max: float
    interval: float
    view_ids: list[int]


def network_size(w0: int, h0: int, max_size: int | None) -> tuple[int, int]:
    """Scale so the long side is at most ``max_size``, then round each side down to a multiple of 64."""
    s = 1.0 if max_size is None else min(1.0, max_size / max(w0, h0))
    w = max(64, int(w0 * s) // 64 * 64)
    h = max(64, int(h0 * s) // 64 * 64)
    return w, h


def find_image(scene: Path, vid: int) -> Path:
    for ext in (".jpg", ".png", ".jpeg", ".JPG", ".PNG"):
        p = scene / "images" / f"{vid:08d}{ext}"
        if p.is_file():
            return p
    raise FileNotFoundError(f"{scene / 'images'}: no image for view {vid:08d} (.jpg or .png)")


def load_views(
    scene: Path,
    ref: int,
    sources: list[int],
    size: tuple[int, int] | None,
    max_size: int | None,
    numdepth: int,
    interval_scale: float,
) -> ViewInputs:
    imgs, ks, es = [], [], []
    ids = [ref, *sources]
    dmin = interval = dmax = 0.0
    for j, vid in enumerate(ids):
        img = load_image(find_image(scene, vid))
        cam = read_cam(scene / "cams" / f"{vid:08d}_cam.txt")
        h0, w0 = img.shape[:2]
        w, h = size if size is not None else network_size(w0, h0, max_size)
        if (w, h) != (w0, h0):
            img = resize_image(img, w, h)
        k = cam.intrinsic.copy()
        k[0, :] *= w / w0
        k[1, :] *= h / h0
        imgs.append(torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))))
        ks.append(k)
        es.append(cam.extrinsic)
        if j == 0:
            dmin, interval, dmax = base_depth_range(cam, numdepth, interval_scale)
    return ViewInputs(torch.stack(imgs), np.stack(ks), np.stack(es), dmin, dmax, interval, ids)


def estimate(model: CDSMVSNet, inputs: ViewInputs, config: CascadeConfig) -> CascadeResult:
    with torch.no_grad():
        return run_cascade(
            model,
            inputs.images,
            inputs.intrinsics,
            inputs.extrinsics,
            inputs.depth_min,
            inputs.depth_max,
            inputs.interval,
            config,
        )



def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--size expects WxH, e.g. 640x512, got {text!r}") from exc
    if w % 64 or h % 64 or w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"--size {text}: both sides must be positive multiples of 64")
    return w, h


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cdsmvs.reference", description=__doc__.splitlines()[0])
    ap.add_argument("scene", type=Path, help="MVSNet-layout scene (images/, cams/, pair.txt)")
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--checkpoint", type=Path, default=None, help="published or cdsmvs checkpoint")
    ap.add_argument("--views", type=int, default=5, help="views per depth map, reference included")
    ap.add_argument("--size", type=parse_size, default=None, help="exact network size WxH")
    ap.add_argument("--max-size", type=int, default=1600, help="long side limit when --size is not given")
    ap.add_argument("--refs", type=str, default=None, help="reference view ids, e.g. 0,1,5 (default all)")
    ap.add_argument("--numdepth", type=int, default=192)
    ap.add_argument("--ndepths", type=str, default="48,32,8")
    ap.add_argument("--ratios", type=str, default="4,1.5,0.75")
    ap.add_argument("--interval-scale", type=float, default=1.0)
    ap.add_argument("--temperature", type=float, default=DEFAULT_TEMPERATURE)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--device", default="cpu", help="torch device: cpu (default), cuda, cuda:1, ...")
    a = ap.parse_args(argv)

    if a.threads > 0:
        torch.set_num_threads(a.threads)
    ckpt = a.checkpoint or DEFAULT_CHECKPOINT
    if not Path(ckpt).is_file():
        print(f"error: checkpoint {ckpt} not found; pass --checkpoint FILE", file=sys.stderr)
        return 2
    pair_path = a.scene / "pair.txt"
    if not pair_path.is_file():
        print(f"error: {pair_path} not found (an MVSNet-layout scene needs pair.txt)", file=sys.stderr)
        return 2
    pairs = dict(read_pair(pair_path))
    refs = [int(r) for r in a.refs.split(",")] if a.refs else sorted(pairs)
    cfg = CascadeConfig(
        ndepths=tuple(int(x) for x in a.ndepths.split(",")),  # type: ignore[arg-type]
        ratios=tuple(float(x) for x in a.ratios.split(",")),  # type: ignore[arg-type]
        temperature=a.temperature,
    )
    try:
        device = torch.device(a.device)
        if device.type == "cuda" and not torch.cuda.is_available():
            raise RuntimeError("this torch has no CUDA (a CPU wheel, or no GPU driver)")
        if device.type == "cuda":
            # Full f32, as on the CPU: TF32 convolutions would move the depths by more than the
            # parity tolerances.
            torch.backends.cuda.matmul.allow_tf32 = False
            torch.backends.cudnn.allow_tf32 = False
    except RuntimeError as exc:
        print(f"error: --device {a.device}: {exc}", file=sys.stderr)
        return 2
    model = load_model(ckpt).to(device)
    (a.out / "depth_est").mkdir(parents=True, exist_ok=True)
    (a.out / "confidence").mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    for ref in refs:
        if ref not in pairs:
            print(f"error: view {ref} is not in {pair_path}", file=sys.stderr)
            return 2
        srcs = [s for s, _ in pairs[ref]][: a.views - 1]
        t0 = time.perf_counter()
        inputs = load_views(a.scene, ref, srcs, a.size, a.max_size, a.numdepth, a.interval_scale)
        inputs.images = inputs.images.to(device)
        res = estimate(model, inputs, cfg)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        dt = time.perf_counter() - t0
        timings[f"{ref:08d}"] = dt
        assert res.refined is not None
        write_pfm(a.out / "depth_est" / f"{ref:08d}.pfm", res.refined[0].cpu().numpy())
        for s, st in enumerate(res.stages):
            write_pfm(a.out / "confidence" / f"{ref:08d}_stage{s + 1}.pfm", st.confidence[0].cpu().numpy())
        print(f"view {ref:08d}: {dt:.2f} s", file=sys.stderr)
    atomic_write_json(
        a.out / "timings.json",
        {
            "seconds_per_view": timings,
            "views": a.views,
            "size": list(inputs.images.shape[-1:-3:-1]) if refs else None,
            "threads": torch.get_num_threads(),
            "device": str(device),
            "checkpoint": str(ckpt),
            "interval_scale": a.interval_scale,
            "ndepths": list(cfg.ndepths),
            "ratios": list(cfg.ratios),
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
