# An image with cdsmvs-run, the Python module and the default models: one machine's runs, or the
# workers (and client) of `python -m cdsmvs.distributed` on a cluster. See docs/install.md.
#
#   make wheel
#   docker build -f docker/Dockerfile -t cdsmvs:0.1.0 .
#   docker run --rm -v "$PWD/examples/synthetic:/scene:ro" -v "$PWD/out:/out" cdsmvs:0.1.0 \
#       cdsmvs-run /scene --out /out/fused.ply --max-size 640 --disp-thresh 0.5
#
# The paper's weights (fetched once into a volume holding the image's data folder):
#   docker run --rm -v cdsmvs-data:/root/.local/share/cdsmvs cdsmvs:0.1.0 \
#       cdsmvs-run models get both_dtu_blended
#   docker run --rm -v cdsmvs-data:/root/.local/share/cdsmvs -v "$PWD/scene:/scene:ro" \
#       -v "$PWD/out:/out" cdsmvs:0.1.0 cdsmvs-run /scene --models both_dtu_blended --out /out/fused.ply
#
# The wheel is abi3 (CPython 3.9 and later) and manylinux_2_28 (glibc 2.28 and later): any
# PYTHON from 3.11 on (onnxruntime 1.31.1's wheels, the image's ONNX Runtime) and any base at
# least as new as Debian 11 do.
ARG PYTHON=3.11
FROM python:${PYTHON}-slim-bookworm
ENV PIP_NO_CACHE_DIR=1 PIP_ROOT_USER_ACTION=ignore
COPY docker/install.sh /tmp/cdsmvs/install.sh
COPY dist/ /tmp/cdsmvs/dist/
COPY python/pyproject.toml /tmp/cdsmvs/runner/pyproject.toml
COPY python/cdsmvs /tmp/cdsmvs/runner/cdsmvs
RUN sh /tmp/cdsmvs/install.sh python /tmp/cdsmvs/dist/cdsmvs_engine-*.whl /tmp/cdsmvs/runner \
    && rm -rf /tmp/cdsmvs \
    && cdsmvs-run --help > /dev/null \
    && cdsmvs-run models list > /dev/null
WORKDIR /work
CMD ["cdsmvs-run", "--help"]
