"""Self-supervised losses for calibrated scenes without depth: each source image is warped into the
reference by the predicted depth and compared with it (SSIM for structure plus L1), taking per pixel the
best source so occlusions do not count, and an edge-aware smoothness term on the normalised inverse depth.

Used by :mod:`cdsmvs.train` on :class:`cdsmvs.data.UnlabelledSceneDataset` samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .pipeline import CascadeResult

SSIM_SHARE = 0.85  # of the photometric error; the rest is L1
STAGE_WEIGHTS = (0.5, 1.0, 2.0)  # as the supervised depth terms (losses.DLOSSW)
REFINE_WEIGHT = 2.0


@dataclass
class PhotometricTerms:
    total: torch.Tensor
    photometric: list[float]  # per stage, then refined
    smoothness: list[float]


def warp_to_reference(
    src: torch.Tensor,
    depth: torch.Tensor,
    k_ref: torch.Tensor,
    e_ref: torch.Tensor,
    k_src: torch.Tensor,
    e_src: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample ``src [B,C,H,W]`` at the source pixel of every reference pixel of ``depth [B,H,W]``.

    ``k_* [B,3,3]`` are for ``H x W``, ``e_* [B,4,4]`` world-to-camera. Pixel ``(x, y)`` is at integer
    coordinates (the homography warp's convention). Returns the warped image and a validity mask
    ``[B,1,H,W]`` (in front of the source camera and inside its image).
    """
    b, _, h, w = src.shape
    rel = torch.matmul(e_src.double(), torch.inverse(e_ref.double()))
    proj = torch.matmul(k_src.double(), torch.matmul(rel[:, :3, :3], torch.inverse(k_ref.double())))
    proj = proj.to(depth.dtype)
    trans = torch.matmul(k_src.double(), rel[:, :3, 3:4]).to(depth.dtype)  # [B,3,1]
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=depth.dtype, device=depth.device),
        torch.arange(w, dtype=depth.dtype, device=depth.device),
        indexing="ij",
    )
    pix = torch.stack([xs.reshape(-1), ys.reshape(-1), torch.ones_like(xs).reshape(-1)], dim=0)
    p = torch.matmul(proj, pix.unsqueeze(0)) * depth.reshape(b, 1, h * w) + trans  # [B,3,HW]
    z = p[:, 2]
    in_front = z > 1e-6
    z = torch.where(in_front, z, torch.ones_like(z))
    px, py = p[:, 0] / z, p[:, 1] / z
    gx = px / ((w - 1) / 2.0) - 1.0
    gy = py / ((h - 1) / 2.0) - 1.0
    inside = in_front & (gx.abs() <= 1.0) & (gy.abs() <= 1.0)
    grid = torch.stack([gx, gy], dim=2).view(b, h, w, 2)
    warped = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return warped, inside.view(b, 1, h, w).to(src.dtype)


def ssim_error(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``(1 - SSIM) / 2`` over 3x3 windows, per pixel and channel, in [0, 1]."""
    c1, c2 = 0.01**2, 0.03**2
    pad = (1, 1, 1, 1)
    x, y = F.pad(x, pad, mode="reflect"), F.pad(y, pad, mode="reflect")
    mx, my = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sx = F.avg_pool2d(x * x, 3, 1) - mx * mx
    sy = F.avg_pool2d(y * y, 3, 1) - my * my
    sxy = F.avg_pool2d(x * y, 3, 1) - mx * my
    num = (2 * mx * my + c1) * (2 * sxy + c2)
    den = (mx * mx + my * my + c1) * (sx + sy + c2)
    return torch.clamp((1 - num / den) / 2, 0.0, 1.0)


def reprojection_error(
    images: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor, depth: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel photometric error of ``depth [B,h,w]``: the smallest over sources of
    ``0.85 SSIM error + 0.15 L1`` (means over channels), and the mask of pixels some source sees.

    ``images [B,V,3,H,W]`` in [0,1] with ``intrinsics [B,V,3,3]`` for ``H x W``; they are resized to the
    depth's resolution (area averaging) and the intrinsics scaled with them.
    """
    b, v, c, hh, ww = images.shape
    h, w = depth.shape[-2:]
    imgs = images.reshape(b * v, c, hh, ww)
    if (h, w) != (hh, ww):
        imgs = F.interpolate(imgs, size=(h, w), mode="area")
    imgs = imgs.view(b, v, c, h, w)
    k = intrinsics.clone()
    k[:, :, 0, :] *= w / ww
    k[:, :, 1, :] *= h / hh
    ref = imgs[:, 0]
    errors, masks = [], []
    for i in range(1, v):
        warped, valid = warp_to_reference(
            imgs[:, i], depth, k[:, 0], extrinsics[:, 0], k[:, i], extrinsics[:, i]
        )
        err = SSIM_SHARE * ssim_error(warped, ref).mean(1, keepdim=True)
        err = err + (1 - SSIM_SHARE) * (warped - ref).abs().mean(1, keepdim=True)
        errors.append(torch.where(valid > 0, err, torch.full_like(err, 2.0)))
        masks.append(valid)
    best = torch.cat(errors, dim=1).min(dim=1).values  # [B,h,w]
    seen = torch.cat(masks, dim=1).amax(dim=1) > 0
    return best, seen


def smoothness(depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware first-order smoothness of the mean-normalised inverse depth, per sample ``[B]``.

    ``depth [B,h,w]``; ``image [B,3,H,W]`` (resized to ``h x w``).
    """
    h, w = depth.shape[-2:]
    if image.shape[-2:] != (h, w):
        image = F.interpolate(image, size=(h, w), mode="area")
    disp = 1.0 / depth.clamp(min=1e-6)
    disp = disp / disp.mean(dim=(1, 2), keepdim=True).clamp(min=1e-12)
    dx = (disp[:, :, 1:] - disp[:, :, :-1]).abs()
    dy = (disp[:, 1:, :] - disp[:, :-1, :]).abs()
    ix = (image[:, :, :, 1:] - image[:, :, :, :-1]).abs().mean(1)
    iy = (image[:, :, 1:, :] - image[:, :, :-1, :]).abs().mean(1)
    return (dx * torch.exp(-ix)).mean(dim=(1, 2)) + (dy * torch.exp(-iy)).mean(dim=(1, 2))


def photometric_loss(
    res: CascadeResult,
    images: torch.Tensor,
    intrinsics: torch.Tensor,
    extrinsics: torch.Tensor,
    use: torch.Tensor,
    photometric_weight: float,
    smoothness_weight: float,
) -> PhotometricTerms:
    """Photometric and smoothness terms of every stage's depth and the refined depth, over the samples
    where ``use [B]`` (bool) is set; zero (with a graph) when none is."""
    outs = [(STAGE_WEIGHTS[s], st.depth) for s, st in enumerate(res.stages)]
    if res.refined is not None:
        outs.append((REFINE_WEIGHT, res.refined))
    total = images.new_zeros(())
    photo_terms: list[float] = []
    smooth_terms: list[float] = []
    if not bool(use.any()):
        zero = sum(d.sum() for _, d in outs) * 0.0
        return PhotometricTerms(total + zero, [0.0] * len(outs), [0.0] * len(outs))
    idx = torch.nonzero(use).flatten()
    imgs, ks, es = images[idx], intrinsics[idx], extrinsics[idx]
    for weight, depth in outs:
        d = depth[idx]
        err, seen = reprojection_error(imgs, ks, es, d)
        photo = err[seen].mean() if bool(seen.any()) else d.sum() * 0.0
        smooth = smoothness(d, imgs[:, 0]).mean()
        total = total + weight * (photometric_weight * photo + smoothness_weight * smooth)
        photo_terms.append(float(photo.detach()))
        smooth_terms.append(float(smooth.detach()))
    return PhotometricTerms(total, photo_terms, smooth_terms)
