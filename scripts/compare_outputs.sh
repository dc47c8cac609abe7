#!/usr/bin/env bash
# Whether two cdsmvs-run builds give byte-identical outputs (a refactor's check): the bundled example
# and DTU scan24 refs 0-2 (published weights, `make official-models`), native and onnx backends.
#   scripts/compare_outputs.sh OLD_BINARY NEW_BINARY [OUT_DIR]
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
shared="${SHARED:-$root/../shared}"
a="$1" b="$2" out="${3:-$(mktemp -d)}"
mkdir -p "$out"
run() { # binary tag scene options...
  local bin="$1" tag="$2" scene="$3"; shift 3
  "$bin" "$scene" --out "$out/$tag.ply" --depth-dir "$out/$tag-depth" -q "$@"
}
cases=(ex)
[ -f "$root/build/official/manifest.json" ] && [ -d "$shared/data/dtu_scan24" ] && cases+=(dtu)
for be in native onnx; do
  for side in a b; do
    bin=$a; [ $side = b ] && bin=$b
    run "$bin" "$side-ex-$be" "$root/examples/synthetic" --models "$root/models" --max-size 640 \
      --disp-thresh 0.5 --backend $be
    if [[ " ${cases[*]} " == *" dtu "* ]]; then
      run "$bin" "$side-dtu-$be" "$shared/data/dtu_scan24" --models "$root/build/official" --size 640x512 \
        --refs 0,1,2 --backend $be
    fi
  done
done
status=0
for c in "${cases[@]}"; do
  for be in native onnx; do
    t="$c-$be"
    ply=same; cmp -s "$out/a-$t.ply" "$out/b-$t.ply" || { ply=DIFFERENT; status=1; }
    n=$(diff -rq "$out/a-$t-depth" "$out/b-$t-depth" | wc -l || true)
    [ "$n" = 0 ] || status=1
    echo "$t: PLY $ply, depth-dir files differing: $n of $(ls "$out/a-$t-depth" | wc -l)"
  done
done
[ ${#cases[@]} = 2 ] || echo "DTU cases skipped: needs $shared/data/dtu_scan24 and make official-models"
echo "outputs in $out"
exit $status
