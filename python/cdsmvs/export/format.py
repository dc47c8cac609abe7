"""What the engine and the export agree on: ONNX versions, the manifest's version, the network's
stage sizes."""

OPSET = 17
# onnxruntime 1.31 reads IR versions up to 11; the onnx package may write newer ones.
IR_VERSION = 8
# 4: the per-pair graphs (feature, stageN_pair, stageN_reg, refine) are no longer written.
MANIFEST_VERSION = 4
CHANNELS = (32, 16, 8)
NDEPTHS = (48, 32, 8)
RATIOS = (4.0, 1.5, 0.75)
