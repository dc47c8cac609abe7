"""The paper's training losses (spec section 8) and depth metrics."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .pipeline import CascadeResult

DLOSSW = (0.5, 1.0, 2.0)
FEATURE_WEIGHT = 5.0
CURVATURE_WEIGHT = 0.1
REFINE_WEIGHT = 2.0


@dataclass
class LossTerms:
    total: torch.Tensor
    depth: list[float]
    feature: list[float]
    curvature: list[float]
    refine: float


def _resize_nearest(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    return F.interpolate(x.view(1, 1, *x.shape[-2:]), size=size, mode="nearest").view(*size)


def feature_loss(
    sims: list[tuple[torch.Tensor, torch.Tensor]],
    hypotheses: torch.Tensor,
    gt: torch.Tensor,
    mask: torch.Tensor,
    base_interval: float,
) -> torch.Tensor:
    """BCE-with-logits on the visibility-weighted mean similarity; the last column is at the gt depth."""
    num = None
    den = None
    for sim, vis in sims:
        num = sim * vis if num is None else num + sim * vis
        den = vis if den is None else den + vis
    assert num is not None and den is not None
    mean_sim = (num / (den + 1e-6))[0]  # [D+1, H, W]
    labels = (torch.abs(hypotheses[0] - gt.unsqueeze(0)) < 0.5 * base_interval).to(mean_sim.dtype)
    labels = torch.cat([labels, torch.ones_like(labels[:1])], dim=0)
    m = mask.unsqueeze(0).expand_as(labels)
    logits = mean_sim[m]
    target = labels[m]
    if target.numel() == 0:
        return mean_sim.sum() * 0.0
    pos = target.sum()
    neg = target.numel() - pos
    pos_weight = (neg / pos.clamp(min=1.0)).detach()
    return F.binary_cross_entropy_with_logits(logits, target, pos_weight=pos_weight)


def cascade_loss(
    res: CascadeResult, gt_full: torch.Tensor, depth_interval: float, dlossw: tuple[float, ...] = DLOSSW
) -> LossTerms:
    """Total training loss of one sample: ``gt_full [H, W]`` (0 = unknown) in scene units."""
    total = gt_full.new_zeros(())
    depth_terms, feat_terms, curv_terms = [], [], []
    for s, st in enumerate(res.stages):
        size = (st.depth.shape[-2], st.depth.shape[-1])
        gt = _resize_nearest(gt_full, size)
        mask = gt > 0
        if mask.any():
            d = F.smooth_l1_loss(st.depth[0][mask] / depth_interval, gt[mask] / depth_interval)
        else:
            d = st.depth.sum() * 0.0
        f = feature_loss(st.sims, st.hypotheses, gt, mask, depth_interval) if st.sims else d * 0.0
        c = st.nc_reg if st.nc_reg is not None else d * 0.0
        total = total + dlossw[s] * (d + FEATURE_WEIGHT * f + CURVATURE_WEIGHT * c)
        depth_terms.append(float(d))
        feat_terms.append(float(f))
        curv_terms.append(float(c))
    refine = 0.0
    if res.refined is not None:
        mask = gt_full > 0
        if mask.any():
            r = F.smooth_l1_loss(res.refined[0][mask] / depth_interval, gt_full[mask] / depth_interval)
            total = total + REFINE_WEIGHT * r
            refine = float(r)
    return LossTerms(total, depth_terms, feat_terms, curv_terms, refine)


def depth_metrics(pred: torch.Tensor, gt: torch.Tensor, interval: float) -> dict[str, float]:
    """abs error, abs_rel, delta<1.25 and precision at 2/4/8 intervals over pixels with gt > 0."""
    mask = (gt > 0) & torch.isfinite(pred) & (pred > 0)
    if not mask.any():
        return {"n": 0.0}
    p, g = pred[mask].double(), gt[mask].double()
    err = (p - g).abs()
    ratio = torch.maximum(p / g, g / p)
    return {
        "n": float(mask.sum()),
        "abs": float(err.mean()),
        "abs_intervals": float((err / interval).mean()),
        "abs_rel": float((err / g).mean()),
        "delta_1.25": float((ratio < 1.25).double().mean()),
        "prec_2": float((err < 2 * interval).double().mean()),
        "prec_4": float((err < 4 * interval).double().mean()),
        "prec_8": float((err < 8 * interval).double().mean()),
    }
