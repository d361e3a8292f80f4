# Set-up and the two jobs a new user runs: `make demo` (the paper experiment) and `make test`.
# `make demo` installs the project alone into .venv (the env and the DMPC: no torch, no Ray);
# `make test` adds every extra the test suite exercises. Nothing outside .venv is touched.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# torch is pinned first so that pip takes the CPU build where one is available (a plain
# `torch` requirement may resolve to a multi-GB CUDA build); override to choose another.
TORCH ?= torch==2.13.0
STAMP := $(VENV)/.installed
CORE := $(VENV)/.installed-core

.PHONY: install install-core demo test lint docs results bench bench-quick clean

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# The env, the DMPC and the evaluation: what `make demo` runs.
$(CORE): pyproject.toml $(VENV)/bin/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

# Everything: the RL baselines (torch first, so that pip takes the CPU build), the other RL
# libraries, Ray, the benchmarks' peers and the test tools.
$(STAMP): pyproject.toml $(VENV)/bin/python
	$(BIN)/python -m pip install --quiet "$(TORCH)"
	$(BIN)/python -m pip install --quiet -e ".[dev,bench,rl]"
	touch $(CORE) $@

install-core: $(CORE)

install: $(STAMP)

demo: $(CORE)
	$(BIN)/vform run --scenario paper --policy dmpc --out runs/paper --overwrite

lint: $(STAMP)
	$(BIN)/ruff check .

test: $(STAMP) lint
	$(BIN)/python -m pytest -q

# The docs site into docs/_build/html, warnings as errors; its env options and CLI pages are
# generated from the code at every build (vform_cli/docs_pages.py).
docs: $(STAMP)
	$(BIN)/sphinx-build -W --keep-going -q -b html docs docs/_build/html

# Every results page (and the README's headline table) from the saved artefacts under
# docs/results/data/; rerunning them is each study's `collect`.
results: $(STAMP)
	$(BIN)/python studies/learning_results.py page
	$(BIN)/python studies/reference_results.py page
	$(BIN)/python studies/suite_results.py page

# Every benchmark script (benchmarks/_*.py are shared helpers, not benchmarks). The full
# runs take minutes each (soak.py: 10^5 control steps); bench-quick runs each in seconds,
# which is what tests/test_benchmarks.py does in `make test`.
BENCHMARKS := $(filter-out benchmarks/_%,$(wildcard benchmarks/*.py))

bench: $(STAMP)
	for script in $(BENCHMARKS); do $(BIN)/python $$script || exit 1; done

bench-quick: $(STAMP)
	for script in $(BENCHMARKS); do $(BIN)/python $$script --quick || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache docs/_build docs/generated
