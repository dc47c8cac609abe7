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
    """``[B, H, W]`` to ``[B, h, w]`` (nearest)."""
    return F.interpolate(x.unsqueeze(1), size=size, mode="nearest").squeeze(1)


def feature_loss(
    sims: list[tuple[torch.Tensor, torch.Tensor]],
    hypotheses: torch.Tensor,
    gt: torch.Tensor,
    mask: torch.Tensor,
    base_interval: torch.Tensor,
) -> torch.Tensor:
    """BCE-with-logits on the visibility-weighted mean similarity; the last column is at the gt depth.

    ``sims``: per source ``(sim [B,D+1,H,W], vis [B,1,H,W])``; ``hypotheses [B,D,H,W]``; ``gt``, ``mask``
    ``[B,H,W]``; ``base_interval [B]``.
    """
    num = None
    den = None
    for sim, vis in sims:
        num = sim * vis if num is None else num + sim * vis
        den = vis if den is None else den + vis
    assert num is not None and den is not None
    mean_sim = num / (den + 1e-6)  # [B, D+1, H, W]
    half = (0.5 * base_interval).view(-1, 1, 1, 1)
    labels = (torch.abs(hypotheses - gt.unsqueeze(1)) < half).to(mean_sim.dtype)
    labels = torch.cat([labels, torch.ones_like(labels[:, :1])], dim=1)
    m = mask.unsqueeze(1).expand_as(labels)
    logits = mean_sim[m]
    target = labels[m]
    if target.numel() == 0:
        return mean_sim.sum() * 0.0
    pos = target.sum()
    neg = target.numel() - pos
    pos_weight = (neg / pos.clamp(min=1.0)).detach()
    return F.binary_cross_entropy_with_logits(logits, target, pos_weight=pos_weight)


def _smooth_l1(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, iv: torch.Tensor) -> torch.Tensor:
    scale = iv.view(-1, 1, 1).expand_as(gt)
    return F.smooth_l1_loss(pred[mask] / scale[mask], gt[mask] / scale[mask])


def cascade_loss(
    res: CascadeResult,
    gt_full: torch.Tensor,
    depth_interval: float | torch.Tensor,
    dlossw: tuple[float, ...] = DLOSSW,
) -> LossTerms:
    """Total training loss of a batch: ``gt_full [B, H, W]`` (0 = unknown) in scene units."""
    if gt_full.dim() == 2:
        gt_full = gt_full.unsqueeze(0)
    iv = torch.as_tensor(depth_interval, dtype=gt_full.dtype).reshape(-1).expand(gt_full.shape[0])
    total = gt_full.new_zeros(())
    depth_terms, feat_terms, curv_terms = [], [], []
    for s, st in enumerate(res.stages):
        size = (st.depth.shape[-2], st.depth.shape[-1])
        gt = _resize_nearest(gt_full, size)
        mask = gt > 0
        d = _smooth_l1(st.depth, gt, mask, iv) if mask.any() else st.depth.sum() * 0.0
        f = feature_loss(st.sims, st.hypotheses, gt, mask, iv) if st.sims else d * 0.0
        c = st.nc_reg if st.nc_reg is not None else d * 0.0
        total = total + dlossw[s] * (d + FEATURE_WEIGHT * f + CURVATURE_WEIGHT * c)
        depth_terms.append(float(d.detach()))
        feat_terms.append(float(f.detach()))
        curv_terms.append(float(c.detach()))
    refine = 0.0
    if res.refined is not None:
        mask = gt_full > 0
        if mask.any():
            r = _smooth_l1(res.refined, gt_full, mask, iv)
            total = total + REFINE_WEIGHT * r
            refine = float(r.detach())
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
