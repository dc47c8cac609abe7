"""The whole cascade in PyTorch for one reference view (inference and training share it)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from .geometry import (
    STAGE_SCALES,
    epipoles,
    homography_warp,
    nearest_half,
    projection,
    scale_intrinsics,
    stage_hypotheses,
)
from .model import CascadeConfig, CDSMVSNet, depth_and_confidence


@dataclass
class StageResult:
    hypotheses: torch.Tensor  # [N, D, H, W]
    depth: torch.Tensor  # [N, H, W]
    confidence: torch.Tensor  # [N, H, W]
    prob: torch.Tensor | None = None  # [N, D, H, W]
    # training extras: per source, (sim [N,D,H,W], vis [N,1,H,W]); NC regulariser
    sims: list[tuple[torch.Tensor, torch.Tensor]] = field(default_factory=list)
    nc_reg: torch.Tensor | None = None


@dataclass
class CascadeResult:
    stages: list[StageResult]
    refined: torch.Tensor | None  # [N, H, W]
    epipoles: list[tuple[np.ndarray, np.ndarray]]  # per source: (ref, src) homogeneous
    features: list[dict[str, list[torch.Tensor]]]  # per source: ref/src features and ref curvature


def pair_epipoles(intrinsics: np.ndarray, extrinsics: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Epipoles of every (reference, source) pair; ``intrinsics [V,3,3]`` at the network size."""
    return [
        epipoles(intrinsics[0], extrinsics[0], intrinsics[i], extrinsics[i])
        for i in range(1, intrinsics.shape[0])
    ]


def _as_batch(
    x: float | Sequence[float] | np.ndarray | torch.Tensor,
    b: int,
    dtype: torch.dtype,
    device: torch.device | None = None,
) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x, dtype=np.float64)).to(device=device, dtype=dtype).reshape(-1)
    if t.numel() == 1 and b > 1:
        t = t.expand(b)
    if t.numel() != b:
        raise ValueError(f"expected {b} depth-range values, got {t.numel()}")
    return t.contiguous()


def run_cascade(
    model: CDSMVSNet,
    images: torch.Tensor,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    depth_min: float | Sequence[float],
    depth_max: float | Sequence[float],
    interval: float | Sequence[float],
    config: CascadeConfig | None = None,
    training: bool = False,
    keep_features: bool = False,
    gt_depth: torch.Tensor | None = None,
) -> CascadeResult:
    """Run the network on one reference view, or on a batch of them.

    ``images [V,3,H,W]`` (or ``[B,V,3,H,W]``) in [0,1], view 0 the reference; ``intrinsics [(B,)V,3,3]``
    for ``H x W``; ``extrinsics [(B,)V,4,4]``; the depth range per sample. Outputs carry a leading batch
    axis (1 for a single view). With ``training`` the per-source similarities (and the similarity at
    ``gt_depth [(B,)H,W]`` appended as a last hypothesis column) are kept for the feature loss.
    """
    cfg = config or CascadeConfig()
    if images.dim() == 4:
        images = images.unsqueeze(0)
        intrinsics = np.asarray(intrinsics)[None]
        extrinsics = np.asarray(extrinsics)[None]
        if gt_depth is not None:
            gt_depth = gt_depth.unsqueeze(0)
    intrinsics = np.asarray(intrinsics, dtype=np.float64)
    extrinsics = np.asarray(extrinsics, dtype=np.float64)
    b, v, _, hh, ww = images.shape
    h, w = hh // 2, ww // 2
    dtype = images.dtype
    dev = images.device
    p = v - 1
    half = nearest_half(images)  # [B,V,3,h,w]
    epis_b = [pair_epipoles(intrinsics[k], extrinsics[k]) for k in range(b)]

    # features: every pair of every sample in one batch; reference copies first, then sources
    refs = half[:, 0:1].expand(b, p, 3, h, w).reshape(b * p, 3, h, w)
    srcs = half[:, 1:].reshape(b * p, 3, h, w)
    ref_epis = np.stack([e[0] for eb in epis_b for e in eb])
    src_epis = np.stack([e[1] for eb in epis_b for e in eb])
    epi_t = torch.from_numpy(np.concatenate([ref_epis, src_epis])).to(device=dev, dtype=dtype)
    feats = model.feature(torch.cat([refs, srcs], dim=0), epi_t, cfg.temperature)

    dmin_t = _as_batch(depth_min, b, dtype, dev)
    dmax_t = _as_batch(depth_max, b, dtype, dev)
    iv_t = _as_batch(interval, b, dtype, dev)

    stages: list[StageResult] = []
    prev_depth: torch.Tensor | None = None
    for s in range(3):
        f = STAGE_SCALES[s]
        feat = feats.features[s]
        ref_feat = feat[: b * p].view(b, p, *feat.shape[1:])
        src_feat = feat[b * p :].view(b, p, *feat.shape[1:])
        curv = feats.curvatures[s]
        ref_curv = curv[: b * p].view(b, p, *curv.shape[1:])
        hs, ws = feat.shape[-2:]
        hyp = stage_hypotheses(
            s, prev_depth, dmin_t, dmax_t, iv_t, cfg.ndepths[s], cfg.ratios[s], (h, w), (hs, ws)
        )
        ref_proj = torch.from_numpy(
            np.stack([projection(scale_intrinsics(intrinsics[k, 0], f), extrinsics[k, 0]) for k in range(b)])
        ).to(dev)
        hyp_w = hyp
        if training and gt_depth is not None:
            gt_s = torch.nn.functional.interpolate(gt_depth.unsqueeze(1), size=(hs, ws), mode="nearest")
            hyp_w = torch.cat([hyp, gt_s], dim=1)
        volume = None
        vis_sum = None
        sims: list[tuple[torch.Tensor, torch.Tensor]] = []
        nd = hyp.shape[1]
        for i in range(p):
            src_proj = torch.from_numpy(
                np.stack(
                    [
                        projection(scale_intrinsics(intrinsics[k, i + 1], f), extrinsics[k, i + 1])
                        for k in range(b)
                    ]
                )
            ).to(dev)
            warped = homography_warp(src_feat[:, i], src_proj, ref_proj, hyp_w)
            warped_gt = None
            if hyp_w is not hyp:
                warped_gt = warped[:, :, nd:]
                warped = warped[:, :, :nd]
            weighted, vis, sim = model.stage_net.pair(s, ref_feat[:, i], warped, ref_curv[:, i])
            if warped_gt is not None:
                sim_gt = (ref_feat[:, i].unsqueeze(2) * warped_gt).sum(dim=1)
                sims.append((torch.cat([sim, sim_gt], dim=1), vis))
            volume = weighted if volume is None else volume + weighted
            vis_sum = vis if vis_sum is None else vis_sum + vis
        assert volume is not None and vis_sum is not None
        cost = volume / (vis_sum.unsqueeze(2) + 1e-6)
        logits = model.cost_regularization[s](cost)
        depth, conf, prob = depth_and_confidence(logits, hyp)
        stages.append(
            StageResult(
                hypotheses=hyp,
                depth=depth,
                confidence=conf,
                prob=prob if training else None,
                sims=sims,
                nc_reg=feats.nc_reg[s] if training else None,
            )
        )
        prev_depth = depth.detach() if training else depth

    refined = model.refine_network(images[:, 0], stages[2].depth, dmin_t, dmax_t, iv_t)
    features: list[dict[str, list[torch.Tensor]]] = []
    if keep_features:
        for i in range(p):
            features.append(
                {
                    "ref": [feats.features[s][i] for s in range(3)],
                    "src": [feats.features[s][b * p + i] for s in range(3)],
                    "ref_curvature": [feats.curvatures[s][i] for s in range(3)],
                }
            )
    return CascadeResult(stages=stages, refined=refined, epipoles=epis_b[0], features=features)
