"""Export the network to ONNX, one graph per part, with a manifest the Rust engine checks.

``python -m cdsmvs.export --checkpoint X --out DIR``

Warping, the hypothesis schedule and the cost volume stay out of the graphs: the engine does them.
"""

from .format import CHANNELS, IR_VERSION, MANIFEST_VERSION, NDEPTHS, OPSET, RATIOS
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
    "VisGraph",
    "cost_head",
    "export_all",
    "kernel_weights",
    "refine_from_res",
    "training_record",
]
