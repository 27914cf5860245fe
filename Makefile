# Two commands do all set-up on a fresh machine: `make serve` and `make test`.
PYTHON ?= python3
# An extra package index for torch; empty: pip's configured indexes only (PyPI by default,
# whose Linux torch is the CUDA build). `make install TORCH_INDEX=https://download.pytorch.org/whl/cpu`
# takes the CPU build (its 2.13.0+cpu sorts above PyPI's 2.13.0). It applies to a fresh .venv:
# pip keeps an installed torch 2.13.0, so `rm -rf .venv` to switch builds.
TORCH_INDEX ?=
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml clients/python/pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]' $(if $(TORCH_INDEX),--extra-index-url $(TORCH_INDEX))
	$(BIN)/python -m pip install -q -e clients/python  # the Python client: its tests and bench/ use it
	touch $(STAMP)

.PHONY: install serve test lint
install: $(STAMP)

serve: $(STAMP)
	$(BIN)/protocomm serve --host $${HOST:-127.0.0.1} --port $${PORT:-8000} --workers $${WORKERS:-1}

lint: $(STAMP)
	$(BIN)/ruff check agents app tests bench clients/python
	$(BIN)/ruff format --check agents app tests bench clients/python
	$(BIN)/mypy agents app
	$(BIN)/mypy --strict clients/python/src
	$(BIN)/lint-imports

test: $(STAMP)
	bash scripts/test.sh
