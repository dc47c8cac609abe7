#!/usr/bin/env bash
# The wheel of `make wheel` on another system: a Debian root made with debootstrap, by default
# Debian 11 (bullseye: glibc 2.31, CPython 3.9; trixie: glibc 2.41, CPython 3.13). In a fresh
# virtualenv there it installs the wheel, fetches the published both_dtu_blended weights with
# `cdsmvs-run models get` from a file:// mirror, and reconstructs examples/synthetic with the
# default and with the fetched weights, with the command and with the module.
# Not part of `make test`: it needs root, deb.debian.org and PyPI, and about 400 MB under ROOT.
# The Python packages are downloaded here (this machine's pip and its certificates) for the
# root's Python and installed there from that folder (pip --no-index).
#   scripts/debian_wheel.sh [SUITE] [ROOT]   (default bullseye /tmp/deb-SUITE; kept for a rerun)
# onnxruntime 1.31.1 has wheels for CPython 3.11 and later only: on an older Python its library is
# taken from the cp311 wheel (the same libonnxruntime.so for every Python) into the virtualenv's
# site-packages/onnxruntime/capi, where the command and the module look for it
# (docs/install.md#cpython-39-and-310); on a newer one pip installs it as the wheel's requirement.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
suite="${1:-bullseye}"
root="${2:-/tmp/deb-$suite}"
shared="${SHARED:-$repo/../shared}"
wheels=("$repo"/dist/cdsmvs_engine-*.whl)
[ -f "${wheels[0]}" ] || { echo "no wheel in $repo/dist: run make wheel" >&2; exit 2; }
ckpt="$shared/weights/official/both_dtu_blended"
[ -d "$ckpt" ] || { echo "$ckpt is absent: the published weights are needed for models get" >&2; exit 2; }
command -v debootstrap >/dev/null || apt-get install -y -qq debootstrap
if [ ! -x "$root/usr/bin/python3" ]; then
  debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates \
    "$suite" "$root" http://deb.debian.org/debian
fi
cp /etc/resolv.conf "$root/etc/resolv.conf"
opt="$root/opt/cdsmvs"
rm -rf "$opt" && mkdir -p "$opt/mirror/pretrained/both_dtu_blended" "$opt/ort"
cp "${wheels[0]}" "$opt/"
cp -r "$repo/examples/synthetic" "$opt/scene"
cp "$ckpt"/* "$opt/mirror/pretrained/both_dtu_blended/"
pip="${PIP:-$repo/.venv/bin/pip}"
pyver=$(chroot "$root" /usr/bin/python3 -c 'import sys; print("%d.%d" % sys.version_info[:2])')
platforms=(--platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64)
# The wheel's requirements (pip download evaluates markers for this machine's Python, not pyver).
reqs=("numpy>=1.24"); [ "${pyver#3.}" -ge 11 ] && reqs+=(onnxruntime==1.31.1)
"$pip" download -q --only-binary=:all: --python-version "$pyver" "${platforms[@]}" -d "$opt/wheels" \
  "${reqs[@]}"
"$pip" download -q onnxruntime==1.31.1 --python-version 3.11 "${platforms[@]}" --only-binary=:all: \
  --no-deps -d "$opt/ort"
mounted=""
cleanup() { [ -n "$mounted" ] && umount "$root/proc"; rm -rf "$opt/mirror"; }
trap cleanup EXIT
mount -t proc proc "$root/proc" && mounted=1
chroot "$root" /usr/bin/env -i PATH=/usr/bin:/bin HOME=/root /bin/bash -euo pipefail -c '
cd /opt/cdsmvs
echo "== $(. /etc/os-release; echo "$PRETTY_NAME"), $(ldd --version | head -1), $(python3 --version)"
ls wheels
rm -rf venv && python3 -m venv venv && . venv/bin/activate
pip install -q --disable-pip-version-check --no-index --find-links wheels ./cdsmvs_engine-*.whl
site=$(python -c "import sysconfig; print(sysconfig.get_paths()[\"purelib\"])")
python -c "import sys; sys.exit(sys.version_info >= (3, 11))" && python - "$site" ort/onnxruntime-*.whl <<"PY"
import sys, zipfile
site, wheel = sys.argv[1], sys.argv[2]
with zipfile.ZipFile(wheel) as z:
    for n in z.namelist():
        if n.startswith("onnxruntime/capi/libonnxruntime"):
            z.extract(n, site)
PY
pip list --disable-pip-version-check 2>/dev/null | grep -i -E "cdsmvs|numpy|onnxruntime" || true
echo "== models get"
time cdsmvs-run models get both_dtu_blended --base-url file:///opt/cdsmvs/mirror
cdsmvs-run models list
echo "== the default weights"
time cdsmvs-run scene --out default.ply --max-size 640 --disp-thresh 0.5
echo "== the fetched weights"
time cdsmvs-run scene --models both_dtu_blended --out published.ply --max-size 640 --disp-thresh 0.5
echo "== the Python module"
python -c "
import cdsmvs_engine as ce
e = ce.Engine(\"both_dtu_blended\", views=3, size=(320, 256))
d = e.estimate(ce.Scene.open(\"scene\"), 0).depth
print(\"Engine(both_dtu_blended) on\", ce.__file__, \"depth\", d.shape, float(d[d > 0].mean()))
"
'
