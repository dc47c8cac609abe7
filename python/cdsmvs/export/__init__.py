"""Export the network to ONNX, one graph per part, with a manifest the Rust engine checks.

``python -m cdsmvs.export --checkpoint X --out DIR``

The hypothesis schedule and the homographies stay out of the graphs: the engine computes them. The
warping and the cost volume are the engine's on its host path, and graphs of their own on its device
path (:mod:`.device_graphs`, the manifest's optional ``device_graphs``).
"""

from .device_graphs import StageRegulariseGraph, StageVolumeGraph
from .format import CHANNELS, DEVICE_GRAPHS, IR_VERSION, MANIFEST_VERSION, NDEPTHS, OPSET, RATIOS
from .graphs import (
    Conv0Graph,
    CostRestGraph,
    FastDynamicConv,
    FeatureGraph,
    FeatureStemGraph,
    FeatureTailGraph,
    RefineGraph,
    RefineResGraph,
    VisGraph,
    cost_head,
    refine_from_res,
)
from .weights import DYNAMIC_LAYERS, kernel_weights
from .writer import export_all, training_record

__all__ = [
    "CHANNELS",
    "DEVICE_GRAPHS",
    "DYNAMIC_LAYERS",
    "IR_VERSION",
    "MANIFEST_VERSION",
    "NDEPTHS",
    "OPSET",
    "RATIOS",
    "Conv0Graph",
    "CostRestGraph",
    "FastDynamicConv",
    "FeatureGraph",
    "FeatureStemGraph",
    "FeatureTailGraph",
    "RefineGraph",
    "RefineResGraph",
    "StageRegulariseGraph",
    "StageVolumeGraph",
    "VisGraph",
    "cost_head",
    "export_all",
    "kernel_weights",
    "refine_from_res",
    "training_record",
]
