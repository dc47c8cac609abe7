"""Geometry-consistent image and depth transforms: resizing scales K, cropping moves the principal point."""

from __future__ import annotations

import numpy as np

from ..io import resize_image


def _nearest_index(n_out: int, n_in: int) -> np.ndarray:
    """Source index per target index for a K-scaled nearest resize: ``round(j * n_in / n_out)``."""
    idx = np.floor(np.arange(n_out, dtype=np.float64) * (n_in / n_out) + 0.5).astype(np.int64)
    return np.clip(idx, 0, n_in - 1)


def resize_depth_nearest(depth: np.ndarray, w: int, h: int) -> np.ndarray:
    """Nearest-neighbour resize of a depth map consistent with scaling K by ``w / w0``, ``h / h0``."""
    h0, w0 = depth.shape[:2]
    if (h0, w0) == (h, w):
        return depth
    return np.ascontiguousarray(depth[np.ix_(_nearest_index(h, h0), _nearest_index(w, w0))])


def resize_view(img: np.ndarray, intrinsic: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear image resize to ``w x h`` with K rows 0/1 scaled by ``w / w0`` and ``h / h0``."""
    h0, w0 = img.shape[:2]
    k = np.array(intrinsic, dtype=np.float64, copy=True)
    if (h0, w0) == (h, w):
        return img, k
    k[0, :] *= w / w0
    k[1, :] *= h / h0
    return resize_image(img, w, h), k


def crop_view(
    img: np.ndarray, intrinsic: np.ndarray, x0: int, y0: int, w: int, h: int
) -> tuple[np.ndarray, np.ndarray]:
    """Crop ``img[y0:y0+h, x0:x0+w]`` and move the principal point accordingly."""
    k = np.array(intrinsic, dtype=np.float64, copy=True)
    k[0, 2] -= x0
    k[1, 2] -= y0
    return np.ascontiguousarray(img[y0 : y0 + h, x0 : x0 + w]), k
