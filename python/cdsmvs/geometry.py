"""Camera maths of the cascade: epipoles, per-level projections, hypotheses and homography warping."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

STAGE_SCALES = (0.125, 0.25, 0.5)


def scale_intrinsics(k: np.ndarray, f: float) -> np.ndarray:
    """``K[0:2, :] *= f`` (the spec's per-level intrinsics)."""
    out = np.array(k, dtype=np.float64, copy=True)
    out[..., 0:2, :] *= f
    return out


def projection(k: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
    """4x4 ``[[K, 0], [0, 1]] @ E``."""
    kk = np.eye(4, dtype=np.float64)
    kk[:3, :3] = k
    return kk @ np.asarray(extrinsic, dtype=np.float64)


def camera_center(extrinsic: np.ndarray) -> np.ndarray:
    e = np.asarray(extrinsic, dtype=np.float64)
    return -e[:3, :3].T @ e[:3, 3]


def project_homogeneous(k: np.ndarray, extrinsic: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Homogeneous pixel ``(x, y, w)`` of a world point, normalised so it never divides by zero.

    Finite points get ``w = 1``; points at infinity in the image (``w`` tiny against ``x, y``)
    get ``w = 0`` and a unit ``(x, y)`` direction.
    """
    e = np.asarray(extrinsic, dtype=np.float64)
    p = np.asarray(k, dtype=np.float64) @ (e[:3, :3] @ point + e[:3, 3])
    norm_xy = float(np.hypot(p[0], p[1]))
    if abs(p[2]) <= 1e-12 * max(norm_xy, 1e-300):
        if norm_xy == 0.0:
            return np.array([1.0, 0.0, 0.0])
        return np.array([p[0] / norm_xy, p[1] / norm_xy, 0.0])
    return np.array([p[0] / p[2], p[1] / p[2], 1.0])


def epipoles(
    k_ref: np.ndarray, e_ref: np.ndarray, k_src: np.ndarray, e_src: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Epipoles of a pair with half-resolution intrinsics given full-network-size ``K``s.

    Returns homogeneous ``(x, y, w)`` for the reference and the source image; never fails.
    """
    kr = scale_intrinsics(k_ref, 0.5)
    ks = scale_intrinsics(k_src, 0.5)
    ref_epi = project_homogeneous(kr, e_ref, camera_center(e_src))
    src_epi = project_homogeneous(ks, e_src, camera_center(e_ref))
    return ref_epi, src_epi


def bilinear_resize(x: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Bilinear, align_corners=False (``[N, C, H, W]``)."""
    return F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False)


def stage_hypotheses(
    stage: int,
    prev_depth: torch.Tensor | None,
    depth_min: torch.Tensor,
    depth_max: torch.Tensor,
    interval: torch.Tensor,
    ndepth: int,
    ratio: float,
    half_size: tuple[int, int],
    stage_size: tuple[int, int],
) -> torch.Tensor:
    """Depth hypotheses ``[N, D, Hs, Ws]`` of a stage (spec section 4).

    Computed at half resolution then resized trilinearly (align_corners=False) to the stage size.
    ``depth_min``, ``depth_max``, ``interval`` are ``[N]``.
    """
    h, w = half_size
    n = depth_min.shape[0]
    dmin = depth_min.view(n, 1, 1, 1)
    dmax = depth_max.view(n, 1, 1, 1)
    if stage == 0 or prev_depth is None:
        steps = torch.linspace(0.0, 1.0, ndepth, dtype=depth_min.dtype, device=depth_min.device)
        values = depth_min.view(n, 1) + (depth_max - depth_min).view(n, 1) * steps.view(1, ndepth)
        hyp = values.view(n, ndepth, 1, 1).expand(n, ndepth, h, w)
    else:
        cur = bilinear_resize(prev_depth.unsqueeze(1), h, w)
        ks = torch.arange(ndepth, dtype=cur.dtype, device=cur.device).view(1, ndepth, 1, 1)
        offsets = (ks - (ndepth - 1) // 2) * (ratio * interval.view(n, 1, 1, 1))
        hyp = torch.maximum(torch.minimum(cur + offsets, dmax), dmin)
    hs, ws = stage_size
    if (hs, ws) == (h, w):
        return hyp.contiguous()
    vol = F.interpolate(hyp.unsqueeze(1), size=(ndepth, hs, ws), mode="trilinear", align_corners=False)
    return vol.squeeze(1)


def homography_warp(
    src_feature: torch.Tensor, src_proj: torch.Tensor, ref_proj: torch.Tensor, hypotheses: torch.Tensor
) -> torch.Tensor:
    """Warp ``src_feature [N,C,H,W]`` to the reference at every hypothesis ``[N,D,H,W]``.

    ``src_proj``/``ref_proj`` are ``[N,4,4]`` at the feature's intrinsics. Bilinear, zeros outside.
    Returns ``[N, C, D, H, W]``.
    """
    n, c, h, w = src_feature.shape
    d = hypotheses.shape[1]
    with torch.no_grad():
        m = torch.matmul(src_proj.double(), torch.inverse(ref_proj.double())).to(src_feature.dtype)
    rot = m[:, :3, :3]
    trans = m[:, :3, 3:4]
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=src_feature.dtype, device=src_feature.device),
        torch.arange(w, dtype=src_feature.dtype, device=src_feature.device),
        indexing="ij",
    )
    ones = torch.ones(h * w, dtype=xs.dtype, device=xs.device)
    xyz = torch.stack([xs.reshape(-1), ys.reshape(-1), ones], dim=0)
    rot_xyz = torch.matmul(rot, xyz.unsqueeze(0))  # [N,3,HW]
    p = rot_xyz.unsqueeze(2) * hypotheses.reshape(n, 1, d, h * w) + trans.view(n, 3, 1, 1)
    z = p[:, 2] + 1e-6
    px = p[:, 0] / z
    py = p[:, 1] / z
    gx = px / ((w - 1) / 2.0) - 1.0
    gy = py / ((h - 1) / 2.0) - 1.0
    grid = torch.stack([gx, gy], dim=3).view(n, d * h, w, 2)
    warped = F.grid_sample(src_feature, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return warped.view(n, c, d, h, w)


def nearest_half(image: torch.Tensor) -> torch.Tensor:
    """Nearest-neighbour half resolution: pixel ``(2i, 2j)``."""
    return image[..., ::2, ::2].contiguous()
