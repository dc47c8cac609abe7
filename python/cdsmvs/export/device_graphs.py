"""The device path's graphs: one cascade stage on the execution provider's device, so that no
cost volume crosses the bus.

Per stage two graphs, chained by the engine through ONNX Runtime's I/O binding (the cost volume
stays in device memory between them):

- :class:`StageVolumeGraph` (``stageN_volume``): the homography warping of every source's features
  (grid sampling, bilinear, zeros outside: the engine's Rust warp), each pair's similarity entropy,
  the visibility network and the visibility-weighted cost volume.
- :class:`StageRegulariseGraph` (``stageN_regularise``): the whole 3D U-Net, the soft-argmax depth
  and the four-hypothesis confidence.

The engine still computes every homography (``warp [P, 3, 4]``: ``M = P_src @ inverse(P_ref)``,
rows 0..2) and the hypotheses ``[D, H, W]``, and feeds them as small tensors.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..model import CDSMVSNet, CostRegNet


def _source_pixels(warp: torch.Tensor, hyp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Source pixel coordinates ``[P, D, H, W]`` of every reference pixel at every hypothesis,
    in the engine's f32 order: ``(M[:3,:3] @ (x, y, 1)) * d + M[:3, 3]``, divided by
    ``z + 1e-6``. The pixel indices come from the tensors (cumulative sums of ones), not from
    Python integers, which the exporter would bake in as constants of the traced size."""
    xs = (torch.ones_like(hyp[0, 0]).cumsum(0) - 1.0).view(1, 1, 1, -1)
    ys = (torch.ones_like(hyp[0, :, 0]).cumsum(0) - 1.0).view(1, 1, -1, 1)
    m = warp.unsqueeze(-1).unsqueeze(-1).unsqueeze(-1)  # [P, 3, 4, 1, 1, 1]
    dep = hyp.unsqueeze(0)
    rows = []
    for r in range(3):
        rxy = m[:, r, 0] * xs + m[:, r, 1] * ys + m[:, r, 2]  # [P, 1, H, W]
        rows.append(rxy * dep + m[:, r, 3])
    z = rows[2] + 1e-6
    return rows[0] / z, rows[1] / z


def _grid(px: torch.Tensor, py: torch.Tensor, src: torch.Tensor) -> torch.Tensor:
    """grid_sample's normalised grid ``[P, D*H, W, 2]`` (align_corners=True) into ``src``
    ``[P, C, Hs, Ws]``. Coordinates outside ``(-1, size)`` (and NaN) are moved to -2, where every
    tap lies in the zero padding, as the Rust warp rejects them (and so that no huge value reaches
    the sampler's integer arithmetic)."""
    hs = torch.ones_like(src[0, 0, :, 0]).sum()
    ws = torch.ones_like(src[0, 0, 0, :]).sum()

    def fix(v: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
        ok = (v > -1.0) & (v < size)
        return torch.where(ok, v, torch.full_like(v, -2.0))

    gx = fix(px, ws) / ((ws - 1.0) / 2.0) - 1.0
    gy = fix(py, hs) / ((hs - 1.0) / 2.0) - 1.0
    p, d, h, w = px.shape
    return torch.stack([gx, gy], dim=-1).view(p, d * h, w, 2)


def _entropy(sim: torch.Tensor) -> torch.Tensor:
    """``-sum_D p log p`` of ``softmax_D(sim)`` ``[P, D, H, W]`` -> ``[P, 1, H, W]``, the softmax
    written out (ONNX Runtime's Softmax on a middle axis transposes the whole tensor)."""
    s = sim - sim.amax(dim=1, keepdim=True)
    lz = torch.log(torch.exp(s).sum(dim=1, keepdim=True))
    lp = s - lz
    return -(torch.exp(lp) * lp).sum(dim=1, keepdim=True)


class StageVolumeGraph(nn.Module):
    """Warping, entropy, visibility and the weighted cost volume of one stage.

    Inputs: ``ref_feature [P, C, H, W]`` (the reference's features of each pair: the
    epipole-dependent weighting makes them differ), ``ref_curvature [P, 1, H, W]`` (their
    ``|NC|``), ``src_feature [P, C, Hs, Ws]``, ``warp [P, 3, 4]`` and ``hypotheses [D, H, W]``.
    Output ``cost [1, C, D, H, W]``: ``sum_i ref_i * warp(src_i) * vis_i / (sum_j vis_j + 1e-6)``.
    """

    def __init__(self, model: CDSMVSNet, stage: int) -> None:
        super().__init__()
        self.vis = model.stage_net.vis[stage]

    def forward(
        self,
        ref_feature: torch.Tensor,
        ref_curvature: torch.Tensor,
        src_feature: torch.Tensor,
        warp: torch.Tensor,
        hypotheses: torch.Tensor,
    ) -> torch.Tensor:
        p, c, h, w = ref_feature.shape
        d = hypotheses.shape[0]
        px, py = _source_pixels(warp, hypotheses)
        grid = _grid(px, py, src_feature)
        warped = F.grid_sample(src_feature, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        warped = warped.view(p, c, d, h, w)
        sim = (ref_feature.unsqueeze(2) * warped).sum(dim=1)
        vis = torch.sigmoid(self.vis(torch.cat([_entropy(sim), ref_curvature], dim=1)))
        weights = ref_feature * (vis / (vis.sum(dim=0, keepdim=True) + 1e-6))
        return (weights.unsqueeze(2) * warped).sum(dim=0, keepdim=True)


class StageRegulariseGraph(nn.Module):
    """The stage's 3D U-Net on ``cost [1, C, D, H, W]``, then (spec section 4) the soft-argmax
    ``depth [1, H, W]`` over ``hypotheses [D, H, W]`` and the ``confidence [1, H, W]``: the
    probability of the four hypotheses around the expected index."""

    def __init__(self, model: CDSMVSNet, stage: int) -> None:
        super().__init__()
        self.reg: CostRegNet = model.cost_regularization[stage]

    def forward(self, cost: torch.Tensor, hypotheses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self.reg(cost)  # [1, D, H, W]
        d = hypotheses.shape[0]
        e = torch.exp(logits - logits.amax(dim=1, keepdim=True))
        prob = e / e.sum(dim=1, keepdim=True)
        depth = (prob * hypotheses.unsqueeze(0)).sum(dim=1)
        ks = torch.arange(d, dtype=prob.dtype).view(1, d, 1, 1)
        index = torch.floor((prob * ks).sum(dim=1, keepdim=True)).clamp(min=0)
        index = torch.minimum(index, (d - 1) * torch.ones_like(index)).long()
        padded = F.pad(prob, (0, 0, 0, 0, 1, 2))
        window = padded[:, 0:d] + padded[:, 1 : d + 1] + padded[:, 2 : d + 2] + padded[:, 3 : d + 3]
        confidence = torch.gather(window, 1, index).squeeze(1)
        return depth, confidence


def stage_reference(
    model: CDSMVSNet,
    stage: int,
    ref_feature: torch.Tensor,
    ref_curvature: torch.Tensor,
    src_feature: torch.Tensor,
    src_proj: torch.Tensor,
    ref_proj: torch.Tensor,
    hypotheses: torch.Tensor,
) -> torch.Tensor:
    """The model's own cost volume (``geometry.homography_warp`` and ``StageNet.pair``) for the
    same inputs, for the tests: ``[1, C, D, H, W]``."""
    from ..geometry import homography_warp

    p = ref_feature.shape[0]
    volume, vis_sum = None, None
    hyp = hypotheses.unsqueeze(0)
    for i in range(p):
        warped = homography_warp(src_feature[i : i + 1], src_proj[i : i + 1], ref_proj[i : i + 1], hyp)
        one = slice(i, i + 1)
        weighted, vis, _ = model.stage_net.pair(stage, ref_feature[one], warped, ref_curvature[one])
        volume = weighted if volume is None else volume + weighted
        vis_sum = vis if vis_sum is None else vis_sum + vis
    assert volume is not None and vis_sum is not None
    return volume / (vis_sum.unsqueeze(2) + 1e-6)
