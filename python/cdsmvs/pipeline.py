"""The whole cascade in PyTorch for one reference view (inference and training share it)."""

from __future__ import annotations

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


def run_cascade(
    model: CDSMVSNet,
    images: torch.Tensor,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    depth_min: float,
    depth_max: float,
    interval: float,
    config: CascadeConfig | None = None,
    training: bool = False,
    keep_features: bool = False,
    gt_depth: torch.Tensor | None = None,
) -> CascadeResult:
    """Run the network on one reference view.

    ``images [V,3,H,W]`` in [0,1] (view 0 the reference), ``intrinsics [V,3,3]`` for ``H x W``,
    ``extrinsics [V,4,4]``. With ``training`` the per-source similarities (and the similarity at
    ``gt_depth`` appended as a last hypothesis column) are kept for the feature loss.
    """
    cfg = config or CascadeConfig()
    v, _, hh, ww = images.shape
    h, w = hh // 2, ww // 2
    dtype = images.dtype
    half = nearest_half(images)
    epis = pair_epipoles(intrinsics, extrinsics)

    # features: all pairs in one batch, reference copies first then sources
    ref_epis = np.stack([e[0] for e in epis])
    src_epis = np.stack([e[1] for e in epis])
    batch = torch.cat([half[0:1].expand(v - 1, -1, -1, -1), half[1:]], dim=0)
    epi_t = torch.from_numpy(np.concatenate([ref_epis, src_epis])).to(dtype)
    feats = model.feature(batch, epi_t, cfg.temperature)

    t = lambda x: torch.tensor([x], dtype=dtype)  # noqa: E731
    dmin_t, dmax_t, iv_t = t(depth_min), t(depth_max), t(interval)

    stages: list[StageResult] = []
    prev_depth: torch.Tensor | None = None
    for s in range(3):
        f = STAGE_SCALES[s]
        feat = feats.features[s]
        ref_feat, src_feat = feat[: v - 1], feat[v - 1 :]
        ref_curv = feats.curvatures[s][: v - 1]
        hs, ws = feat.shape[-2:]
        hyp = stage_hypotheses(
            s, prev_depth, dmin_t, dmax_t, iv_t, cfg.ndepths[s], cfg.ratios[s], (h, w), (hs, ws)
        )
        ref_proj = torch.from_numpy(projection(scale_intrinsics(intrinsics[0], f), extrinsics[0]))
        volume = None
        vis_sum = None
        sims: list[tuple[torch.Tensor, torch.Tensor]] = []
        for i in range(1, v):
            src_proj = torch.from_numpy(projection(scale_intrinsics(intrinsics[i], f), extrinsics[i]))
            hyp_i = hyp
            if training and gt_depth is not None:
                gt_s = torch.nn.functional.interpolate(
                    gt_depth.view(1, 1, hh, ww), size=(hs, ws), mode="nearest"
                )
                hyp_i = torch.cat([hyp, gt_s.view(1, 1, hs, ws)], dim=1)
            warped = homography_warp(src_feat[i - 1 : i], src_proj.unsqueeze(0), ref_proj.unsqueeze(0), hyp_i)
            warped_gt = None
            if hyp_i is not hyp:
                warped_gt = warped[:, :, hyp.shape[1] :]
                warped = warped[:, :, : hyp.shape[1]]
            weighted, vis, sim = model.stage_net.pair(s, ref_feat[i - 1 : i], warped, ref_curv[i - 1 : i])
            if warped_gt is not None:
                sim_gt = (ref_feat[i - 1 : i].unsqueeze(2) * warped_gt).sum(dim=1)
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

    refined = model.refine_network(images[0:1], stages[2].depth, dmin_t, dmax_t, iv_t)
    features: list[dict[str, list[torch.Tensor]]] = []
    if keep_features:
        for i in range(v - 1):
            features.append(
                {
                    "ref": [feats.features[s][i] for s in range(3)],
                    "src": [feats.features[s][v - 1 + i] for s in range(3)],
                    "ref_curvature": [feats.curvatures[s][i] for s in range(3)],
                }
            )
    return CascadeResult(stages=stages, refined=refined, epipoles=epis, features=features)
