#!/usr/bin/env bash
# The published checkpoints converted by `cdsmvs-run models get` (no torch) against their torch
# exports (`python -m cdsmvs.export`): DTU scan24 refs 0-2 at 640x512, native and onnx backends;
# per checkpoint and backend, how many depth values are bit-identical and the largest and 99th
# percentile difference in units of the depth interval.
#   scripts/compare_published.sh [BINARY] [OUT_DIR]
# With BASELINE=build/old_official (a prefix: BASELINE_dtu_only...), the torch exports are also
# compared with that earlier export of the same checkpoints (how far a re-export moved).
# Torch exports: build/official (both_dtu_blended, `make official-models`) and
# build/official_NAME (`.venv/bin/python -m cdsmvs.export --checkpoint ... --out build/official_NAME`).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
shared="${SHARED:-$root/../shared}"
bin="${1:-$root/target/release/cdsmvs-run}"
out="${2:-$(mktemp -d)}"
py="${PY:-$root/.venv/bin/python}"
mirror="$out/mirror"
for n in both_dtu_blended dtu_only fine_tuning_on_blended; do
  mkdir -p "$mirror/pretrained/$n"
  for f in "$shared/weights/official/$n"/*; do ln -sf "$f" "$mirror/pretrained/$n/"; done
done
for n in both_dtu_blended dtu_only fine_tuning_on_blended; do
  torch_dir="$root/build/official_$n"; [ $n = both_dtu_blended ] && torch_dir="$root/build/official"
  [ -f "$torch_dir/manifest.json" ] || { echo "$n: skipped, no torch export in $torch_dir"; continue; }
  "$bin" models get $n --base-url "file://$mirror" --dir "$out/fetched" -q >/dev/null
  base_dir="${BASELINE:-}"; [ -n "$base_dir" ] && [ $n != both_dtu_blended ] && base_dir="${BASELINE}_$n"
  sides="torch fetched"; [ -n "$base_dir" ] && sides="torch fetched baseline"
  for be in native onnx; do
    for side in $sides; do
      m="$torch_dir"; [ $side = fetched ] && m="$out/fetched/$n"; [ $side = baseline ] && m="$base_dir"
      "$bin" "$shared/data/dtu_scan24" --models "$m" --size 640x512 --interval-scale 1.06 --refs 0,1,2 \
        --backend $be --out "$out/$n-$be-$side.ply" --depth-dir "$out/$n-$be-$side" -q
    done
    for other in ${sides#torch }; do
    "$py" - "$out/$n-$be-torch" "$out/$n-$be-$other" "$n $be torch vs $other" <<'PY'
import sys, pathlib, numpy as np
def pfm(p):
    with open(p, "rb") as f:
        f.readline(); w, h = map(int, f.readline().split()); s = float(f.readline())
        return np.fromfile(f, "<f4" if s < 0 else ">f4").reshape(h, w)
a, b, tag = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]), sys.argv[3]
interval = 2.5 * 1.06  # DTU's cam files: depth_interval 2.5, times --interval-scale
same = total = 0; diffs = []
for p in sorted(a.glob("*.pfm")):
    if "_conf" in p.name: continue
    x, y = pfm(p), pfm(b / p.name)
    same += int((x.view(np.uint32) == y.view(np.uint32)).sum()); total += x.size
    diffs.append(np.abs(x.astype(np.float64) - y) / interval)
d = np.concatenate([t.ravel() for t in diffs])
print(f"{tag}: {same} of {total} depth values bit-identical; |diff|/interval max {d.max():.3g}, "
      f"p99 {np.percentile(d, 99):.3g}, p99.9 {np.percentile(d, 99.9):.3g}")
PY
    done
  done
done
echo "outputs in $out"
