# The README's commands. `make serve` and `make test` work on a fresh machine: they create the
# project's virtualenv with ONNX Runtime (from the PyPI wheel) when it is missing.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
ORT_VERSION ?= 1.31.1
ORT_STAMP := $(VENV)/.ort-$(ORT_VERSION)
MODEL ?= models/tiny-clip
CARGO ?= cargo
ARGS ?=

.PHONY: all venv build serve test lint fmt bench bench-model reward-bench clean

all: build

$(ORT_STAMP):
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --disable-pip-version-check "onnxruntime==$(ORT_VERSION)" numpy
	touch $@

## venv: the project's virtualenv with ONNX Runtime (the server finds it on its own)
venv: $(ORT_STAMP)

build: venv
	$(CARGO) build --release --bins

## serve: build and serve $(MODEL) on 127.0.0.1:50051 (metrics on 127.0.0.1:9464)
serve: build
	./target/release/reward-server --model $(MODEL) $(ARGS)

## test: every test that runs without a GPU or downloads
test: venv
	$(CARGO) test --all-targets

lint:
	$(CARGO) fmt --check
	$(CARGO) clippy --all-targets -- -D warnings

fmt:
	$(CARGO) fmt

## bench: criterion benches of preprocessing and tokenization
bench: venv
	$(CARGO) bench --bench preprocess --bench tokenize

clean:
	$(CARGO) clean
	rm -rf $(VENV)
