# Set-up and the two jobs a new user runs: `make demo` (the paper experiment) and `make test`.
# Both create .venv with the project and every extra installed; nothing outside it is touched.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# torch is pinned first so that pip takes the CPU build where one is available (a plain
# `torch` requirement may resolve to a multi-GB CUDA build); override to choose another.
TORCH ?= torch==2.13.0
STAMP := $(VENV)/.installed

.PHONY: install demo test lint bench bench-quick clean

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

# Every benchmark script (benchmarks/_*.py are shared helpers, not benchmarks). The full
# runs take minutes each (soak.py: 10^5 control steps); bench-quick runs each in seconds,
# which is what tests/test_benchmarks.py does in `make test`.
BENCHMARKS := $(filter-out benchmarks/_%,$(wildcard benchmarks/*.py))

bench: $(STAMP)
	for script in $(BENCHMARKS); do $(BIN)/python $$script || exit 1; done

bench-quick: $(STAMP)
	for script in $(BENCHMARKS); do $(BIN)/python $$script --quick || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
