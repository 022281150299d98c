# The README's two commands: `make demo` (the main job on the built-in synthetic cohort)
# and `make test` (the test suite). Both create .venv and install everything on first use.

PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
# A CPU build of torch 2.13.0 must go in first: a loose `torch` requirement would pull a
# CUDA build of several GB. constraints.txt pins every other package to the versions that
# made docs/ (README, "Development", says how to refresh it).
TORCH  ?= torch==2.13.0
DEMO   ?= demo
PRESET ?= quick
# `make test` runs the test files in parallel (pytest-xdist), one worker per core up to 4
# (each test file stays on one worker, so its module fixtures are built once);
# TEST_WORKERS=0 runs them in this process.
TEST_WORKERS ?= auto
XDIST  := -n $(TEST_WORKERS) --maxprocesses 4 --dist loadfile

.PHONY: demo test test-all lint bench clean

$(BIN)/.installed: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -c constraints.txt "$(TORCH)"
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[dev,ray]"
	touch $@

demo: $(BIN)/.installed
	$(BIN)/vdmadrl reproduce --preset $(PRESET) --out $(DEMO)

test: $(BIN)/.installed
	$(BIN)/python -m pytest $(XDIST)

test-all: $(BIN)/.installed
	$(BIN)/python -m pytest $(XDIST) -m ""

lint: $(BIN)/.installed
	$(BIN)/ruff check src tests benchmarks

bench: $(BIN)/.installed
	for b in benchmarks/*.py; do [ $$b = benchmarks/jax_probe.py ] || $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) $(DEMO) .pytest_cache
