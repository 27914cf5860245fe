# Two commands do all set-up on a fresh machine: `make serve` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

.PHONY: install serve test lint
install: $(STAMP)

serve: $(STAMP)
	$(BIN)/protocomm serve --host $${HOST:-127.0.0.1} --port $${PORT:-8000} --workers $${WORKERS:-1}

lint: $(STAMP)
	$(BIN)/ruff check agents app tests bench
	$(BIN)/ruff format --check agents app tests bench
	$(BIN)/mypy agents app
	$(BIN)/lint-imports

test: $(STAMP)
	bash scripts/test.sh
