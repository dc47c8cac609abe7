"""What the engine and the export agree on: ONNX versions, the manifest's version, the network's
stage sizes."""

OPSET = 17
# onnxruntime 1.31 reads IR versions up to 11; the onnx package may write newer ones.
IR_VERSION = 8
# 4: the per-pair graphs (feature, stageN_pair, stageN_reg, refine) are no longer written.
# 5: the device path's optional graphs (stageN_volume, stageN_regularise) are written.
MANIFEST_VERSION = 5
CHANNELS = (32, 16, 8)
NDEPTHS = (48, 32, 8)
RATIOS = (4.0, 1.5, 0.75)
# Optional graphs: only the device path (`--warp graph`) runs them; a model set without them still
# works on every other path.
DEVICE_GRAPHS = tuple(f"stage{s}_{part}" for s in (1, 2, 3) for part in ("volume", "regularise"))
