# Lumistage developer targets. Everything lives in .venv/ at the repo root,
# created on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The CPU build of torch kept on disk by this machine type; elsewhere the
# PyTorch CPU index gives the same build without the CUDA libraries.
TORCH_VERSION := 2.13.0
TORCH_CPU_INDEX := https://download.pytorch.org/whl/cpu

.PHONY: setup run test lint bench package package-test clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	( $(BIN)/python -m pip install -q --no-index --no-deps "torch==$(TORCH_VERSION)" \
	    && $(BIN)/python -m pip install -q "torch==$(TORCH_VERSION)" ) \
	  || $(BIN)/python -m pip install -q torch --index-url $(TORCH_CPU_INDEX) \
	  || $(BIN)/python -m pip install -q torch
	$(BIN)/python -m pip install -q -e ".[dev]"
	$(BIN)/python -m pipeline.fit.warmup  # compile the fitting kernels once (numba's cache)
	touch $(STAMP)

run: setup
	$(BIN)/lumistage studio

lint: setup
	$(BIN)/ruff check .
	$(BIN)/lint-imports

test: lint
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/lumistage bench synth
	$(BIN)/lumistage bench fit --rig kang2018-gt --points 2000
	$(BIN)/lumistage bench train --rig mini
	$(BIN)/lumistage bench reconstruct

package: setup
	$(BIN)/python packaging/build.py

package-test: package
	$(BIN)/python -m pytest -q -m package tests

clean:
	rm -rf build dist
