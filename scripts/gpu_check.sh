#!/usr/bin/env bash
# The GPU check of issue 15, prepared to run in one go on a machine with an NVIDIA GPU: build the
# engine, then scripts/bench_vs_pytorch.py --device cuda --warp graph (the device path: features and
# cost volumes stay on the GPU) against the PyTorch reference on the same GPU at 640x512 and
# 1536x1152 (DTU scan24, published weights); one JSON line per size, each with
# "gpu_check": {"faster_2x": ..., "parity_ok": ...}. Exit status 0 only when every line passes.
#
# Needs: ../shared (the scene and the checkpoint), a Python with CUDA torch and ONNX Runtime's GPU
# build (`make venv-dev gpu-runtime`, or PY=/path/to/python whose onnxruntime is onnxruntime-gpu
# 1.31.1 with the nvidia-* CUDA 13 / cuDNN 9 wheels beside it), and cargo or a built
# target/release/cdsmvs-run. Environment: PY, DEVICE (default cuda:0), WARP (default graph; host
# times the host path), SCENE, THREADS, SIZES.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
DEVICE=${DEVICE:-cuda:0}
WARP=${WARP:-graph}
SCENE=${SCENE:-../shared/data/dtu_scan24}
THREADS=${THREADS:-$(nproc)}
SIZES=${SIZES:-"640x512:5 1536x1152:3"}   # size:reference views (the first is the warm-up)
CKPT=../shared/weights/official/both_dtu_blended/cds_mvsnet.ckpt

if command -v cargo >/dev/null 2>&1; then
  cargo build --release --bin cdsmvs-run
fi
[ -x target/release/cdsmvs-run ] || { echo "error: no target/release/cdsmvs-run and no cargo to build it" >&2; exit 1; }
# The GPU build of ONNX Runtime, found through the Python that has it.
ORT_DYLIB_PATH=$("$PY" - <<'PY'
import glob, os, sys
import onnxruntime as ort
if "CUDAExecutionProvider" not in ort.get_available_providers():
    sys.exit(f"error: {ort.__file__} is not the GPU build (providers {ort.get_available_providers()}); run `make gpu-runtime`")
libs = sorted(glob.glob(os.path.join(os.path.dirname(ort.__file__), "capi", "libonnxruntime.so*")))
print(libs[-1])
PY
)
export ORT_DYLIB_PATH
"$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'error: this torch sees no GPU')"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader >&2 || true
# The device path needs the manifest-5 graphs (stageN_volume, stageN_regularise).
if ! grep -q '"stage1_volume"' build/official/manifest.json 2>/dev/null; then
  PYTHONPATH=python "$PY" -m cdsmvs.export --checkpoint "$CKPT" --out build/official >&2
fi

status=0
for spec in $SIZES; do
  size=${spec%%:*}; refs=${spec##*:}
  line=$(PYTHONPATH=python "$PY" scripts/bench_vs_pytorch.py "$SCENE" --python "$PY" --size "$size" \
    --refs "$refs" --threads "$THREADS" --device "$DEVICE" --backend onnx --warp "$WARP")
  # Parity as on the CPU (tests/engine_fixture.rs): 99th percentile within 0.01 depth intervals.
  echo "$line" | "$PY" -c '
import json, sys
r = json.loads(sys.stdin.read())
r["gpu_check"] = {"faster_2x": r["time_ratio"] <= 0.5, "parity_ok": r["parity"]["p99"] <= 0.01}
print(json.dumps(r))
sys.exit(0 if all(r["gpu_check"].values()) else 1)
' || status=1
done
exit $status
