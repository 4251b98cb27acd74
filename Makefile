# The README's commands. `make serve` and `make test` work on a fresh machine: they create the
# project's virtualenv with ONNX Runtime (from the PyPI wheel) when it is missing.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
ORT_VERSION ?= 1.31.1
ORT_STAMP := $(VENV)/.ort-$(ORT_VERSION)
# OpenVINO (`--device openvino`): the onnxruntime-openvino wheel's library, in its own virtualenv
# (the wheel cannot share one with onnxruntime). Its newest release is built on ONNX Runtime 1.24.
OPENVINO_VERSION ?= 1.24.1
OPENVINO_VENV := .venv-openvino
OPENVINO_STAMP := $(OPENVINO_VENV)/.ort-openvino-$(OPENVINO_VERSION)
# Expanded when a recipe runs, after the virtualenv exists.
OPENVINO_LIB = $(firstword $(wildcard $(OPENVINO_VENV)/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.*))
# bf16 where the CPU has AMX (2-3x here); without it OpenVINO's bf16 is slower than fp32.
OPENVINO_PRECISION ?= $(if $(shell grep -m 1 -ow amx_bf16 /proc/cpuinfo 2>/dev/null),bf16,fp32)
MODEL ?= models/snake-clip
# The trajectory reward heads served with the default model: every head it ships under heads/
# (trained by `reward-head train`); a head only works with the CLIP it was trained on, so another
# MODEL serves no head unless HEADS says.
HEADS ?= $(if $(filter models/snake-clip,$(MODEL)),--model-heads)
CARGO ?= cargo
ARGS ?=
# The Python client and deployment tests: pinned test dependencies plus the client package itself,
# reinstalled whenever its sources change. They run against the debug server binary, which
# `cargo test` has just built.
PY_CLIENT := clients/python
PY_REQUIREMENTS := $(PY_CLIENT)/requirements-test.txt deploy/requirements-test.txt
PY_CLIENT_SOURCES := $(PY_CLIENT)/pyproject.toml $(shell find $(PY_CLIENT)/src -name '*.py' -o -name '*.pyi' -o -name py.typed 2>/dev/null)
PY_STAMP := $(VENV)/.python-tests
PIP := $(VENV)/bin/pip --quiet --disable-pip-version-check
PYTEST := $(VENV)/bin/python -m pytest -q -rs -p no:cacheprovider --timeout=300
TEST_SERVER := target/debug/reward-server

.PHONY: all venv openvino-venv python-venv build serve serve-openvino test test-python test-deploy server-debug lint fmt bench bench-model reward-bench clean storm chaos fuzz

all: build

$(ORT_STAMP):
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --disable-pip-version-check "onnxruntime==$(ORT_VERSION)" numpy
	touch $@

## venv: the project's virtualenv with ONNX Runtime (the server finds it on its own)
venv: $(ORT_STAMP)

$(OPENVINO_STAMP):
	$(PYTHON) -m venv $(OPENVINO_VENV)
	$(OPENVINO_VENV)/bin/pip install --quiet --disable-pip-version-check "onnxruntime-openvino==$(OPENVINO_VERSION)"
	touch $@

## openvino-venv: .venv-openvino with the onnxruntime-openvino wheel (its library runs --device openvino)
openvino-venv: $(OPENVINO_STAMP)

$(PY_STAMP): $(ORT_STAMP) $(PY_REQUIREMENTS) $(PY_CLIENT_SOURCES)
	$(PIP) install $(addprefix -r ,$(PY_REQUIREMENTS))
	rm -rf $(PY_CLIENT)/build
	$(PIP) install --force-reinstall --no-deps ./$(PY_CLIENT)
	$(VENV)/bin/pip check
	touch $@

## python-venv: .venv plus the Python client (installed from clients/python) and its test tools
python-venv: $(PY_STAMP)

## build: every binary of both crates in release mode (reward-server, reward-bench, snake-ppo, reward-head)
build: venv
	$(CARGO) build --release --workspace --bins

# What --device auto (the default) looks for on this platform: the onnxruntime-openvino library
# on x86-64 (the plain library's CPU provider elsewhere).
AUTO_VENVS := $(if $(filter x86_64,$(shell uname -m)),openvino-venv)
# The servers the Python and deployment tests start run the reference path (exact figures, fast
# starts); --device auto has its own tests (tests/startup.rs, tests/openvino.rs).
TEST_DEVICE := cpu

## serve: build (the server crate only) and serve $(MODEL) and its reward head on 127.0.0.1:50051, on the fastest verified path (--device auto)
serve: venv $(AUTO_VENVS)
	$(CARGO) build --release -p reward-server --bin reward-server
	./target/release/reward-server --model $(MODEL) $(HEADS) $(ARGS)

## serve-openvino: `make serve` on OpenVINO, bf16 on CPUs with AMX (this machine's fastest path; README, GPUs and other execution providers)
serve-openvino: venv openvino-venv
	$(CARGO) build --release -p reward-server --bin reward-server
	./target/release/reward-server --model $(MODEL) $(HEADS) --device openvino \
		--openvino-precision $(OPENVINO_PRECISION) --ort-lib $(OPENVINO_LIB) $(ARGS)

## test: every test that runs without a GPU or downloads (Rust, then Python client and deployment)
test: venv openvino-venv
	@test -n "$(OPENVINO_LIB)" || { echo "no libonnxruntime.so in $(OPENVINO_VENV): make openvino-venv failed"; exit 1; }
	$(CARGO) test --workspace --all-targets
	REWARD_TEST_OPENVINO_LIB=$(abspath $(OPENVINO_LIB)) $(CARGO) test --workspace --test openvino --test bench_device --test io_binding -- --ignored
	@if command -v ffmpeg >/dev/null && command -v ffprobe >/dev/null; then \
		echo "$(CARGO) test --workspace --test trajectory --test lerobot -- --ignored"; \
		$(CARGO) test --workspace --test trajectory --test lerobot -- --ignored; \
	else \
		echo "WARNING: ffmpeg is not installed: the video tests are SKIPPED (apt-get install ffmpeg)"; \
	fi
	$(MAKE) test-python test-deploy

# The binary `cargo test --workspace --all-targets` builds (with the tests' feature set), so
# after `cargo test` nothing recompiles.
server-debug:
	$(CARGO) test --workspace --all-targets --no-run

## test-python: the Python client and gym wrappers against a real server (pytest)
test-python: $(PY_STAMP) server-debug
	REWARD_SERVER_BIN=$(TEST_SERVER) REWARD_DEVICE=$(TEST_DEVICE) $(PYTEST) $(PY_CLIENT)/tests

## test-deploy: Dockerfile, Kubernetes manifests, dashboard and alerts against a real Prometheus
test-deploy: $(PY_STAMP) server-debug
	@command -v prometheus >/dev/null && command -v promtool >/dev/null || \
		echo "WARNING: Debian's prometheus package is not installed: the dashboard and alert tests will be SKIPPED (apt-get install prometheus)"
	REWARD_SERVER_BIN=$(TEST_SERVER) REWARD_DEVICE=$(TEST_DEVICE) $(PYTEST) deploy/tests

# The property tests of every reader of outside bytes (src/fuzz.rs) with many more cases than
# the 256 of `make test`. What they find becomes a named regression test.
FUZZ_CASES ?= 20000

## fuzz: the property tests of images, requests, head and prompt files and model configs, $(FUZZ_CASES) cases each (src/fuzz.rs)
fuzz:
	PROPTEST_CASES=$(FUZZ_CASES) $(CARGO) test -p reward-server --lib fuzz::

# Not part of `make test` (minutes of two cores at full load): the release server under storms.
STORM_SECONDS ?= 60
STORM_MIN_CALLS ?= 100000

## storm: 64 grpcio callers for $(STORM_SECONDS) s of cancellations and 1-20 ms deadlines against the release server; fails on any unreadable answer or INTERNAL, or under $(STORM_MIN_CALLS) calls (docs/api.md#compression)
storm: $(PY_STAMP)
	$(CARGO) build --release -p reward-server --bin reward-server
	$(VENV)/bin/python tools/grpc_storm.py --server target/release/reward-server --model $(MODEL) \
		--seconds $(STORM_SECONDS) --min-calls $(STORM_MIN_CALLS)

## chaos: `make storm`, then three release replicas under 64 callers through kill -9, SIGTERM and a rolling restart, balanced by the client and by HAProxy (docs/deployment.md#storms-and-failover)
chaos: storm
	@command -v haproxy >/dev/null || { echo "haproxy is not installed (apt-get install haproxy): make chaos needs it"; exit 1; }
	$(VENV)/bin/python tools/chaos.py --via client --server target/release/reward-server --model $(MODEL)
	$(VENV)/bin/python tools/chaos.py --via haproxy --server target/release/reward-server --model $(MODEL)

# The Python client's checks, configured in its pyproject.toml (ruff: lint and format; mypy
# --strict), with the pinned tools of requirements-lint.txt in .venv beside the client and its
# test dependencies (mypy reads them).
PY_LINT_REQUIREMENTS := $(PY_CLIENT)/requirements-lint.txt
PY_LINT_STAMP := $(VENV)/.python-lint
PY_TOOLS := $(abspath $(VENV))/bin

$(PY_LINT_STAMP): $(PY_STAMP) $(PY_LINT_REQUIREMENTS)
	$(PIP) install -r $(PY_LINT_REQUIREMENTS)
	$(VENV)/bin/pip check
	touch $@

## lint: cargo fmt and clippy; ruff (lint and format) and mypy --strict on the Python client
lint: $(PY_LINT_STAMP)
	$(CARGO) fmt --all --check
	$(CARGO) clippy --workspace --all-targets -- -D warnings
	cd $(PY_CLIENT) && $(PY_TOOLS)/ruff check .
	cd $(PY_CLIENT) && $(PY_TOOLS)/ruff format --check .
	cd $(PY_CLIENT) && $(PY_TOOLS)/mypy

fmt:
	$(CARGO) fmt --all

## demo: serve $(MODEL) and train the Snake for a short run (STEPS=6000, PROMPT="a red snake")
demo: build
	MODEL=$(MODEL) ./scripts/demo.sh

## pendulum: check PPO on Pendulum (3 seeds x 150k steps), curves in runs/pendulum.png
pendulum:
	$(CARGO) run --release -p reward-train --example pendulum -- --out runs

## bench: criterion benches of preprocessing and tokenization
bench: venv
	$(CARGO) bench -p reward-server --bench preprocess --bench tokenize
	$(CARGO) bench -p reward-train --bench snake

clean:
	$(CARGO) clean
	rm -rf $(VENV) $(OPENVINO_VENV) $(PY_CLIENT)/build $(PY_CLIENT)/src/*.egg-info
