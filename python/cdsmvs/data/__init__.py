"""Training data sets in the MVSNet layouts: synthetic scenes (``cdsmvs.synth``), DTU training, BlendedMVS,
and the real RGB-D frames of Microsoft 7-Scenes (``../shared/data/seven_scenes``).

Every loader returns, per sample (a reference view and its best ``num_views - 1`` source views):

* ``imgs`` ``[V, 3, H, W]`` float32 RGB in [0, 1] (``value / 255``), view 0 the reference;
* ``intrinsics`` ``[V, 3, 3]`` and ``extrinsics`` ``[V, 4, 4]`` (world-to-camera), float32, for the
  returned image size;
* ``depth_values`` ``[numdepth]`` float32 base hypotheses ``depth_min + k * depth_interval``;
* ``depth_interval``, ``depth_min``, ``depth_max`` (floats; ``depth_max`` is the last hypothesis);
* ``depth_gt`` ``[H, W]`` float32 ground-truth depth of the reference view at the image size and ``mask``
  ``[H, W]`` bool (``depth_gt > 0``);
* ``view_ids`` ``[V]`` int64 and ``scene`` (str).

Geometry follows the spec: resizing an image to ``W x H`` scales row 0 of K by ``W / w0`` and row 1 by
``H / h0``; depth maps are resized by nearest neighbour consistently with that (target pixel ``j`` takes
source pixel ``round(j * w0 / W)``). Cropping at ``(x0, y0)`` subtracts the offset from the principal point.
Random crops are drawn from ``(seed, epoch, index)`` (see :meth:`set_epoch`), so they are reproducible.

Common options of all loaders: ``num_views`` (reference + sources; references with fewer listed sources
are skipped and counted in ``skipped``), ``size = (W, H)`` (resize), ``crop = (W, H)`` (after resizing;
centred, or random with ``random_crop``), ``numdepth``, ``interval_scale``, ``seed``,
``random_sources`` (draw the sources at random from the best ``source_pool`` listed, instead of taking
the best ``num_views - 1``) and ``use_depth_max_field`` (see :func:`cdsmvs.io.base_depth_range`).

Modules: :mod:`.base` (what every loader shares), :mod:`.views` (resizing and cropping with K), one per data
set: :mod:`.mvsnet`, :mod:`.dtu`, :mod:`.blendedmvs`, :mod:`.seven_scenes`, :mod:`.unlabelled`.
"""

from __future__ import annotations

from .base import PathLike, SceneList
from .blendedmvs import BlendedMVSDataset
from .dtu import DTUTrainDataset
from .mvsnet import MVSNetTrainDataset
from .seven_scenes import (
    SEVEN_SCENES_COLOUR_BASELINE,
    SEVEN_SCENES_COLOUR_F,
    SEVEN_SCENES_EDGE_JUMP,
    SEVEN_SCENES_EDGE_MARGIN,
    SEVEN_SCENES_HOLE_MARGIN,
    SEVEN_SCENES_TRAIN,
    SEVEN_SCENES_VAL,
    SevenScenesDataset,
    register_depth_to_colour,
    seven_scenes_colour_cam,
    seven_scenes_depth,
)
from .unlabelled import UnlabelledSceneDataset
from .views import crop_view, resize_depth_nearest, resize_view

__all__ = [
    "BlendedMVSDataset",
    "DTUTrainDataset",
    "MVSNetTrainDataset",
    "PathLike",
    "SEVEN_SCENES_COLOUR_BASELINE",
    "SEVEN_SCENES_COLOUR_F",
    "SEVEN_SCENES_EDGE_JUMP",
    "SEVEN_SCENES_EDGE_MARGIN",
    "SEVEN_SCENES_HOLE_MARGIN",
    "SEVEN_SCENES_TRAIN",
    "SEVEN_SCENES_VAL",
    "SceneList",
    "SevenScenesDataset",
    "UnlabelledSceneDataset",
    "crop_view",
    "register_depth_to_colour",
    "resize_depth_nearest",
    "resize_view",
    "seven_scenes_colour_cam",
    "seven_scenes_depth",
]
