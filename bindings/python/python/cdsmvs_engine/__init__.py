"""cdsmvs_engine: the cdsmvs multi-view stereo engine (Rust, ONNX Runtime) for Python pipelines.

Calibrated photographs to depth maps to one fused, coloured point cloud, with the same code and
numbers as ``cdsmvs-run``::

    import cdsmvs_engine as ce

    scene = ce.Scene.open("examples/synthetic")          # MVSNet, COLMAP or Middlebury, detected
    engine = ce.Engine(views=3, size=(320, 256))          # the default models installed with it
    estimates = [engine.estimate(scene, i) for i in range(len(scene))]
    print(estimates[0].depth.shape, estimates[0].confidences[2].max())
    cloud = ce.fuse(scene, estimates, disp_thresh=0.5)
    cloud.write_ply("fused.ply")

The paper's weights: ``ce.get_models("both_dtu_blended")`` fetches them (no torch), then
``ce.Engine("both_dtu_blended")`` runs them. Scenes can also be built from numpy arrays
(:meth:`Scene.from_arrays`). Calls that compute release the GIL. Errors are :class:`Error`
subclasses carrying the engine's message: bad options and data are :class:`ValueError`, files
:class:`OSError`, ONNX Runtime :class:`RuntimeError`.
"""

from ._errors import (
    Error,
    FusionError,
    InvalidDataError,
    InvalidOptionError,
    IoError,
    ModelError,
    OnnxRuntimeError,
    OutOfMemoryError,
)
from ._models import FetchError, get_models
from ._native import (
    ORT_VERSION,
    Cloud,
    Engine,
    Estimate,
    Scene,
    View,
    enable_logging,
    fuse,
    write_ply,
    write_ply_points,
)
from ._runtime import find_onnxruntime

__version__ = "0.1.0"

__all__ = [
    "ORT_VERSION",
    "Cloud",
    "Engine",
    "Error",
    "Estimate",
    "FetchError",
    "FusionError",
    "InvalidDataError",
    "InvalidOptionError",
    "IoError",
    "ModelError",
    "OnnxRuntimeError",
    "OutOfMemoryError",
    "Scene",
    "View",
    "enable_logging",
    "find_onnxruntime",
    "fuse",
    "get_models",
    "write_ply",
    "write_ply_points",
]
