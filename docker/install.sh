#!/bin/sh
# The install steps of docker/Dockerfile, also run by bindings/python/tests/test_install.py in a
# fresh virtualenv: install.sh PYTHON WHEEL RUNNER_SOURCE
#   PYTHON         the interpreter to install into (its pip)
#   WHEEL          dist/cdsmvs_engine-*.whl of `make wheel`: the module, cdsmvs-run, the default
#                  models; ONNX Runtime 1.31.1 and numpy come as its requirements
#   RUNNER_SOURCE  a copy of python/ (pyproject.toml, cdsmvs/): `python -m cdsmvs.distributed`,
#                  installed without the PyTorch requirements the runner does not need
set -eu
python=$1
wheel=$2
runner=$3
"$python" -m pip install -q --disable-pip-version-check "$wheel" 'dask[distributed]>=2024.1'
"$python" -m pip install -q --disable-pip-version-check --no-deps "$runner"
