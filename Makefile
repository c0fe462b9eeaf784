# The targets CI and the README use. `make test` and `make demo` each do all
# set-up on a fresh machine (Python 3.11 + a Rust toolchain): a virtual
# environment in .venv, the Python dependencies, and the compiled module.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.deps-installed

.PHONY: setup build test test-rust test-python train demo bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet "maturin>=1.7,<2"
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

# Rebuilds the extension in place whenever Rust sources changed (the
# editable install from `setup` already points Python at python/).
build: setup
	VIRTUAL_ENV=$(CURDIR)/$(VENV) $(BIN)/maturin develop --release --quiet --skip-install

test-rust:
	cargo test --workspace --exclude coral-py

test-python: build
	$(BIN)/python -m mypy.stubtest coral._sim
	$(BIN)/python -m mypy python/coral tools
	$(BIN)/python -m pytest -q

test: test-rust test-python

# The main job: CORAL on the built-in default town (500k steps).
train: build
	$(BIN)/coral train

demo: build
	$(BIN)/coral demo

bench:
	cargo bench -p coral-sim

clean:
	rm -rf $(VENV) target
