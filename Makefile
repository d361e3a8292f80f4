# Set-up and the two jobs a new user runs: `make demo` (the paper experiment) and `make test`.
# Both create .venv with the project and every extra installed; nothing outside it is touched.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# torch is pinned first so that pip takes the CPU build where one is available (a plain
# `torch` requirement may resolve to a multi-GB CUDA build); override to choose another.
TORCH ?= torch==2.13.0
STAMP := $(VENV)/.installed

.PHONY: install demo test lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "$(TORCH)"
	$(BIN)/python -m pip install --quiet -e ".[dev,bench,rl]"
	touch $@

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/vform run --scenario paper --policy dmpc --out runs/paper --overwrite

lint: $(STAMP)
	$(BIN)/ruff check .

test: $(STAMP) lint
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	for script in benchmarks/*.py; do $(BIN)/python $$script || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
