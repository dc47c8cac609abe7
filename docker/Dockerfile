# An image with cdsmvs-run, the Python module and the default models: one machine's runs, or the
# workers (and client) of `python -m cdsmvs.distributed` on a cluster. See docs/install.md.
#
#   make wheel
#   docker build -f docker/Dockerfile -t cdsmvs:0.1.0 .
#   docker run --rm -v "$PWD/examples/synthetic:/scene:ro" -v "$PWD/out:/out" cdsmvs:0.1.0 \
#       cdsmvs-run /scene --out /out/fused.ply --max-size 640 --disp-thresh 0.5
#
# PYTHON must be the CPython the wheel was built for (its cpXY tag: `make wheel` builds for the
# .venv's interpreter) and the base's glibc at least the wheel's manylinux floor (bookworm: 2.36).
ARG PYTHON=3.11
FROM python:${PYTHON}-slim-bookworm
ENV PIP_NO_CACHE_DIR=1 PIP_ROOT_USER_ACTION=ignore
COPY docker/install.sh /tmp/cdsmvs/install.sh
COPY dist/ /tmp/cdsmvs/dist/
COPY python/pyproject.toml /tmp/cdsmvs/runner/pyproject.toml
COPY python/cdsmvs /tmp/cdsmvs/runner/cdsmvs
RUN sh /tmp/cdsmvs/install.sh python /tmp/cdsmvs/dist/cdsmvs_engine-*.whl /tmp/cdsmvs/runner \
    && rm -rf /tmp/cdsmvs \
    && cdsmvs-run --help > /dev/null
WORKDIR /work
CMD ["cdsmvs-run", "--help"]
