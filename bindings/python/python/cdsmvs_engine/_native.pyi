"""Type stubs of the compiled module `cdsmvs_engine._native` (see `src/*.rs` for the code)."""

from collections.abc import Sequence
from os import PathLike
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

_Path = str | PathLike[str]

ORT_VERSION: str

class View:
    """One calibrated view of a :class:`Scene` (a copy; changing it does not change the scene)."""

    @property
    def index(self) -> int: ...
    @property
    def name(self) -> str: ...
    @property
    def image_path(self) -> Path | None:
        """The image file, or ``None`` for a view built in memory."""
    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...
    @property
    def depth_range(self) -> tuple[float, float, float | None, int | None] | None:
        """``(depth_min, interval, depth_max, num)`` as read, or ``None``."""
    @property
    def K(self) -> NDArray[np.float64]:
        """3x3 intrinsics of the image at its stored size."""
    @property
    def world_to_camera(self) -> NDArray[np.float64]:
        """4x4 world-to-camera matrix."""

class Scene:
    """Calibrated views and, per view, its ranked source views."""

    @staticmethod
    def open(
        path: _Path,
        *,
        kind: Literal["mvsnet", "colmap", "middlebury"] | None = None,
        numdepth: int | None = None,
        max_sources: int | None = None,
        depth_percentile: float | None = None,
        depth_margin: float | None = None,
        image_dir: _Path | None = None,
        use_bounding_box: bool | None = None,
        bbox_margin: float | None = None,
        masks: _Path | None = None,
        cache_mb: int = 32,
    ) -> Scene:
        """Opens an MVSNet folder, a COLMAP model (distorted cameras undistorted on load) or a
        Middlebury folder (detected unless ``kind`` names it); the keywords are the Rust
        ``SceneOptions``; ``masks``: the mask folder (default ``masks/`` beside ``images/``)."""
    @staticmethod
    def from_pycolmap(
        reconstruction: Any,
        image_dir: _Path,
        *,
        numdepth: int | None = None,
        max_sources: int | None = None,
        depth_percentile: float | None = None,
        depth_margin: float | None = None,
        masks: _Path | None = None,
        cache_mb: int = 32,
    ) -> Scene:
        """The scene of a ``pycolmap.Reconstruction`` whose image names are relative to ``image_dir``;
        ``masks``: the mask folder (default ``masks/`` beside ``image_dir``)."""
    @staticmethod
    def from_arrays(
        images: Sequence[NDArray[np.uint8]],
        intrinsics: Sequence[ArrayLike],
        extrinsics: Sequence[ArrayLike],
        depth_ranges: Sequence[tuple[float, float]] | None = None,
        *,
        names: Sequence[str] | None = None,
        pairs: Sequence[Sequence[int]] | None = None,
        numdepth: int | None = None,
        max_sources: int | None = None,
        masks: Sequence[ArrayLike | None] | None = None,
    ) -> Scene:
        """A scene from ``HxWx3`` uint8 images, 3x3 ``K`` and 4x4 world-to-camera matrices and
        ``(near, far)`` depth ranges (``None``: from the frustums' overlap); ``pairs`` (source
        indices per view, best first) default to a ranking from the camera geometry; ``masks``:
        per view ``None`` or an ``HxW`` array, 0 / ``False`` where the view gives no depth."""
    @property
    def views(self) -> list[View]: ...
    @property
    def names(self) -> list[str]: ...
    @property
    def pairs(self) -> list[list[tuple[int, float]]]:
        """Per view its sources as ``(view index, score)``, best first."""
    @property
    def root(self) -> Path: ...
    @property
    def in_memory(self) -> bool: ...
    @property
    def volume(self) -> tuple[list[float], list[float]] | None:
        """``(min corner, max corner)`` of the box the scene declares (Middlebury), or ``None``."""
    def image(self, index: int) -> NDArray[np.uint8]:
        """View ``index``'s image as the engine decodes it, ``[H, W, 3]`` RGB."""
    def mask(self, index: int) -> NDArray[np.uint8] | None:
        """View ``index``'s mask ``[H, W]`` (0 = masked, 1 = kept), or ``None``."""
    def index(self, name: str) -> int: ...
    def __len__(self) -> int: ...

class Estimate:
    """The depth map of one reference view (arrays handed over from the engine, not copied)."""

    @property
    def depth(self) -> NDArray[np.float32]:
        """Refined depth ``[H, W]`` (0: none)."""
    @property
    def stage_depths(self) -> list[NDArray[np.float32]]: ...
    @property
    def confidences(self) -> list[NDArray[np.float32]]:
        """Per stage, coarse to fine, the confidence at the stage's resolution."""
    @property
    def colors(self) -> NDArray[np.uint8]:
        """The reference image at the depth map's size, ``[H, W, 3]``."""
    @property
    def reference(self) -> int: ...
    @property
    def name(self) -> str: ...
    @property
    def view_indices(self) -> list[int]:
        """Scene indices of the views used, reference first."""
    @property
    def K(self) -> NDArray[np.float64]:
        """3x3 intrinsics of the depth map's grid."""
    @property
    def world_to_camera(self) -> NDArray[np.float64]: ...
    @property
    def depth_range(self) -> tuple[float, float]: ...
    @property
    def depth_interval(self) -> float: ...
    @property
    def timings(self) -> dict[str, float]:
        """Seconds per part of the network (``total``: the whole estimate, loading excluded)."""
    def confidence_full(self, stage: int) -> NDArray[np.float32]:
        """Stage ``stage``'s confidence resized (nearest) to the depth map's grid."""
    def write_depth_maps(self, directory: _Path) -> Path:
        """Writes the files ``cdsmvs-run --depth-dir`` writes for this view; returns the PFM."""

class Engine:
    """CDS-MVSNet on ONNX Runtime or the engine's own kernels."""

    def __init__(
        self,
        models: _Path | None = None,
        *,
        views: int | None = None,
        numdepth: int | None = None,
        ndepths: tuple[int, int, int] | Sequence[int] | None = None,
        ratios: tuple[float, float, float] | Sequence[float] | None = None,
        interval_scale: float | None = None,
        size: tuple[int, int] | None = None,
        max_size: int | None = None,
        pad: bool = False,
        threads: int | None = None,
        temperature: float | None = None,
        ort_library: _Path | None = None,
        backend: Literal["auto", "native", "onnx"] | None = None,
        lean_memory: bool | None = None,
        device: str | None = None,
        warp: Literal["auto", "host", "graph"] | None = None,
        cpu_level: Literal["auto", "avx512", "avx2", "portable"] | None = None,
        conv: Literal["fast", "direct"] | None = None,
    ) -> None: ...
    def estimate(self, scene: Scene, reference: int | str) -> Estimate:
        """The depth map of view ``reference`` (index or name); releases the GIL."""
    @property
    def options(self) -> dict[str, object]: ...
    @property
    def models(self) -> Path: ...
    @property
    def backend(self) -> Literal["native", "onnx"]: ...

class Cloud:
    """A fused point cloud, one row per point."""

    @property
    def points(self) -> NDArray[np.float32]:
        """``[N, 3]`` world coordinates."""
    @property
    def normals(self) -> NDArray[np.float32]:
        """``[N, 3]`` unit normals (zero where none could be estimated)."""
    @property
    def colors(self) -> NDArray[np.uint8]:
        """``[N, 3]`` RGB."""
    @property
    def origins(self) -> NDArray[np.uint32]:
        """``[N, 4]``: estimate position in the list fused, pixel x, pixel y, agreeing views."""
    @property
    def kept_fraction(self) -> NDArray[np.float32]: ...
    @property
    def summary(self) -> str: ...
    @property
    def track_offsets(self) -> NDArray[np.uint64]:
        """``[N + 1]``: point ``i``'s track is ``track_elements[track_offsets[i]:track_offsets[i + 1]]``."""
    @property
    def track_elements(self) -> NDArray[np.uint32]:
        """``[M, 3]``: estimate position in the list fused, pixel x, pixel y (reference pixel first)."""
    def write_ply(self, path: _Path, *, ascii: bool = False) -> None: ...
    def write_sparse_model(
        self, path: _Path, scene: Scene, *, max_points: int | None = None
    ) -> tuple[int, int, int]:
        """Writes a COLMAP sparse model (cameras/images/points3D.bin, points3D.ply); returns
        (images, points, track elements)."""
    def __len__(self) -> int: ...

def fuse(
    scene: Scene,
    estimates: Sequence[Estimate],
    *,
    method: Literal["gipuma", "consistency"] = "gipuma",
    prob_thresholds: Sequence[float] | None = None,
    disp_thresh: float | None = None,
    num_consistent: int | None = None,
    normal_thresh: float | None = None,
    reproj_px: float | None = None,
    rel_depth: float | None = None,
    min_views: int | None = None,
    range_end_mask: float | None = None,
    volume_crop: bool = True,
) -> Cloud:
    """Fuses the estimates' depth maps into one cloud, as ``cdsmvs-run`` does; releases the GIL."""

def write_ply(path: _Path, cloud: Cloud, *, ascii: bool = False) -> None: ...
def write_ply_points(
    path: _Path, points: ArrayLike, normals: ArrayLike, colors: NDArray[np.uint8], *, ascii: bool = False
) -> None: ...
def enable_logging(level: str = "warn") -> None:
    """Sends the engine's log to standard error at ``level`` (or a ``RUST_LOG``-style filter)."""
