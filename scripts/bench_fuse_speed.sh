#!/usr/bin/env bash
# Per-view time of `cdsmvs-run fuse`, two binaries side by side: OLD and NEW alternate in ROUNDS
# (the host may be shared: each round runs both, one after the other), each run's PLY compared
# byte for byte with the first OLD one, with `uptime` before each round and the CPU time of each run.
#
#   scripts/bench_fuse_speed.sh OLD NEW SCENE STORE [ROUNDS] [fuse options...]
#
# e.g. scripts/bench_fuse_speed.sh /tmp/old target/release/cdsmvs-run ../shared/data/dtu_scan24 \
#        build/scan24_store 3 --threads 2
set -euo pipefail
old=$1 new=$2 scene=$3 store=$4 rounds=${5:-3}
shift $(($# < 5 ? $# : 5))
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
views=$(find "$store/records" -name '*.json' | wc -l)
echo "views $views, options: $*"
for r in $(seq 1 "$rounds"); do
    echo "round $r: $(uptime)"
    for side in old new; do
        bin=$old
        [ "$side" = new ] && bin=$new
        /usr/bin/time -f "%e %U %S %M" -o "$tmp/time" "$bin" fuse "$scene" --work "$store" --out "$tmp/$side.ply" -q "$@"
        read -r wall user sys rss <"$tmp/time"
        [ -f "$tmp/ref.ply" ] || cp "$tmp/old.ply" "$tmp/ref.ply"
        same=identical
        cmp -s "$tmp/ref.ply" "$tmp/$side.ply" || same=DIFFERENT
        awk -v s="$side" -v w="$wall" -v u="$user" -v y="$sys" -v m="$rss" -v n="$views" -v c="$same" 'BEGIN {
            printf "  %-3s wall %6.1f s (%.3f s a view), cpu %6.1f s (user %.1f, sys %.1f), peak RSS %d MB, PLY %s\n",
                s, w, w / n, u + y, u, y, m / 1024, c }'
    done
done
