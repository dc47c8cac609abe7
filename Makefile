# cdsmvs: the two commands a newcomer needs are `make demo` and `make test`.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
SHARED ?= ../shared
OFFICIAL_CKPT := $(SHARED)/weights/official/both_dtu_blended/cds_mvsnet.ckpt
CARGO_FLAGS ?= --release

.PHONY: demo test wheel gpu-runtime openvino-runtime venv-runtime venv-dev build official-models published-models rust-test python-test python-engine-test lint fuzz bench clean

# ONNX Runtime only (what the engine needs at run time).
$(VENV)/.runtime:
	python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q onnxruntime==1.31.1
	touch $@

# Everything for the Python side and the tests (CPU torch).
$(VENV)/.dev: $(VENV)/.runtime python/pyproject.toml
	$(PIP) install -q -e 'python/[dev,distributed]'
	touch $@

## make gpu-runtime: ONNX Runtime's GPU build (CUDA 13 and cuDNN 9 wheels) in the .venv, for --device cuda/tensorrt
# The GPU wheel's files replace the CPU wheel's in site-packages/onnxruntime (it has the CPU provider
# too); run it again after anything reinstalls onnxruntime.
gpu-runtime: $(VENV)/.runtime
	$(PIP) install -q 'onnxruntime-gpu[cuda,cudnn]==1.31.1'
	$(PIP) install -q --force-reinstall --no-deps 'onnxruntime-gpu==1.31.1'

## make openvino-runtime: OpenVINO's plugin for ONNX Runtime (beside onnxruntime 1.31.1), for --device openvino
$(VENV)/.openvino: $(VENV)/.runtime
	$(PIP) install -q --no-deps onnxruntime-ep-openvino==1.8.1
	touch $@

openvino-runtime: $(VENV)/.openvino

venv-runtime: $(VENV)/.runtime
venv-dev: $(VENV)/.dev

build:
	cargo build $(CARGO_FLAGS)

## make demo: build the engine and reconstruct the bundled example scene into fused.ply
demo: $(VENV)/.runtime build
	# --disp-thresh 0.5: our synthetic-trained weights are less exact than the published ones (DTU default 0.1)
	./target/release/cdsmvs-run examples/synthetic --out fused.ply --depth-dir out/demo_depth --max-size 640 --disp-thresh 0.5

# The published weights exported to ONNX into a git-ignored folder (tests compare against them).
build/official/manifest.json: $(VENV)/.dev $(wildcard python/cdsmvs/export/*.py) python/cdsmvs/model.py
	@if [ -f "$(OFFICIAL_CKPT)" ]; then \
		$(PY) -m cdsmvs.export --checkpoint $(OFFICIAL_CKPT) --out build/official; \
	else echo "skip: $(OFFICIAL_CKPT) not found, tests that need the published weights will skip"; fi

official-models: build/official/manifest.json

## make published-models [PUBLISHED=both_dtu_blended|dtu_only|fine_tuning_on_blended] [PUBLISHED_URL=BASE]:
## download the authors' checkpoint (BASE/pretrained/NAME/...), check its pinned SHA-256 and export it
## into build/published/NAME (the --models folder; see docs/outputs.md)
PUBLISHED ?= both_dtu_blended
PUBLISHED_URL ?= https://raw.githubusercontent.com/TruongKhang/cds-mvsnet/main
PUBLISHED_OUT ?= build/published
published-models: $(VENV)/.dev
	$(PY) -m cdsmvs.published --name "$(PUBLISHED)" --base-url "$(PUBLISHED_URL)" --out "$(PUBLISHED_OUT)"

# The OpenVINO plugin for tests/devices.rs (x86-64 Linux wheels).
rust-test: $(VENV)/.dev official-models openvino-runtime
	cargo test $(CARGO_FLAGS) -- --test-threads=1

python-test: $(VENV)/.dev
	$(PY) -m pytest -q python/tests

# The Python module over the engine (bindings/python, PyO3 + maturin): the wheel of `make wheel`
# installed into $(VENV) as a user installs it (a plain `pip install ./bindings/python` gives the
# module alone, without the command and the models). Its tests compare it with the cdsmvs-run
# built by `build`, and install it into a fresh virtualenv (bindings/python/tests/test_install.py).
$(VENV)/.engine: $(VENV)/.runtime wheel
	$(PIP) install -q --force-reinstall --no-deps dist/cdsmvs_engine-*.whl
	touch $@

## make wheel: one wheel in dist/ with the Python module, the cdsmvs-run command and the default models
# One wheel for CPython 3.9 and later (abi3) and glibc 2.28 and later (manylinux_2_28: RHEL/Rocky 8,
# Ubuntu 20.04, Debian 11): the command and the module are linked by zig against glibc 2.28's
# symbols (cargo-zigbuild, maturin --zig). Each has its own target folder (target/wheel-command/ and
# target/$(WHEEL_TRIPLE)/): their zig linker wrappers differ, so in one folder each build would
# invalidate the other's compiled dependencies and every `make wheel` would rebuild both. The command is copied in with its line tables stripped (as maturin
# strips the module), the models are models/. See docs/install.md.
WHEEL_DATA := bindings/python/cdsmvs_engine._native.data
WHEEL_TRIPLE := x86_64-unknown-linux-gnu
WHEEL_GLIBC := 2.28
WHEEL_COMMAND_TARGET := $(CURDIR)/target/wheel-command
WHEEL_TOOLS := PATH=$(abspath $(VENV))/bin:$$PATH CARGO_TARGET_DIR=$(CURDIR)/target
wheel: build $(VENV)/.runtime
	$(PIP) install -q 'maturin>=1.9,<2' 'ziglang==0.17.1' 'cargo-zigbuild==0.24.1'
	$(WHEEL_TOOLS) CARGO_TARGET_DIR=$(WHEEL_COMMAND_TARGET) cargo zigbuild $(CARGO_FLAGS) --bin cdsmvs-run --target $(WHEEL_TRIPLE).$(WHEEL_GLIBC)
	rm -rf $(WHEEL_DATA) && mkdir -p $(WHEEL_DATA)/scripts $(WHEEL_DATA)/data/share/cdsmvs
	objcopy --strip-debug $(WHEEL_COMMAND_TARGET)/$(WHEEL_TRIPLE)/release/cdsmvs-run $(WHEEL_DATA)/scripts/cdsmvs-run
	cp -r models $(WHEEL_DATA)/data/share/cdsmvs/models
	rm -f dist/cdsmvs_engine-*.whl
	cd bindings/python && $(WHEEL_TOOLS) maturin build -q --release --zig --target $(WHEEL_TRIPLE) \
		--compatibility manylinux_$(subst .,_,$(WHEEL_GLIBC)) --interpreter $(abspath $(PY)) --out $(CURDIR)/dist
	rm -rf $(WHEEL_DATA)
	@ls -l dist/cdsmvs_engine-*.whl

python-engine-test: $(VENV)/.dev $(VENV)/.engine build
	$(PY) -m pytest -q bindings/python/tests

lint: $(VENV)/.dev
	python3 scripts/module_cycles.py src
	cargo fmt --check
	cargo clippy $(CARGO_FLAGS) --all-targets -- -D warnings
	$(VENV)/bin/ruff check python scripts
	cd bindings/python && cargo fmt --check && $(abspath $(VENV))/bin/ruff check python tests
	cd bindings/python && CARGO_TARGET_DIR=$(CURDIR)/target PYO3_PYTHON=$(abspath $(PY)) \
		cargo clippy $(CARGO_FLAGS) --all-targets -- -D warnings

# The fuzzing harness (tests/fuzz.rs): FUZZ_SECONDS per reader, 10 readers.
FUZZ_SECONDS ?= 20
fuzz:
	FUZZ_SECONDS=$(FUZZ_SECONDS) cargo test $(CARGO_FLAGS) --test fuzz -- --ignored --test-threads=1 --nocapture

## make test: set up and run every test, Rust and Python
test: lint rust-test python-test python-engine-test fuzz

## make bench: the end-to-end comparison with the PyTorch reference and the criterion benches
bench: $(VENV)/.dev build official-models
	$(PY) scripts/bench_vs_pytorch.py $(SHARED)/data/dtu_scan24
	cargo bench

clean:
	rm -rf build out fused.ply
