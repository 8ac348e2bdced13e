# Pip path: `make test` and `make demo` work from a fresh clone with nothing sourced.
# .venv is built once and refreshed only when the requirements or the setup files change.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
PYTEST_ARGS ?=

.PHONY: all venv test lint demo clean

all: test

venv: $(STAMP)

$(STAMP): requirements.txt setup.py setup.cfg package.xml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -r requirements.txt
	$(BIN)/python -m pip install --no-deps --use-pep517 -e .
	touch $@

lint: $(STAMP)
	$(BIN)/ruff check .

test: lint
	$(BIN)/python -m pytest $(PYTEST_ARGS)

demo: $(STAMP)
	$(BIN)/vhmpc demo

# The solve-time benchmark (README, Performance): installs the bench-only extras
# (bench/requirements.txt) into .venv, then writes $(BENCH_OUT)/bench.json.
BENCH_OUT ?= runs/bench
.PHONY: bench
bench: $(STAMP)
	$(BIN)/python -m pip install -q -r bench/requirements.txt
	OPENBLAS_NUM_THREADS=1 $(BIN)/vhmpc bench --out $(BENCH_OUT)

clean:
	rm -rf $(VENV) build install log *.egg-info .pytest_cache .ruff_cache .hypothesis
