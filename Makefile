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

# Measured strength of the tests (docs/testing.md). Neither runs inside `make test`.
# coverage: the whole suite under coverage.py with the node subprocesses measured too
# (.coveragerc: patch = subprocess); report under $(COVERAGE_OUT).
COVERAGE_OUT ?= runs/coverage
COV = COVERAGE_FILE=$(abspath $(COVERAGE_OUT))/.coverage COVERAGE_RCFILE=$(abspath .coveragerc) \
	$(BIN)/python -m coverage
.PHONY: coverage mutate strength-deps
strength-deps: $(STAMP)
	$(BIN)/python -m pip install -q -r test/requirements-strength.txt

# A failing test does not stop the report (the leading -); pytest's summary says so.
coverage: strength-deps
	rm -rf $(COVERAGE_OUT) && mkdir -p $(COVERAGE_OUT)
	-$(COV) run -m pytest $(PYTEST_ARGS)
	$(COV) combine -q
	$(COV) report > $(COVERAGE_OUT)/report.txt
	$(COV) json -q -o $(COVERAGE_OUT)/coverage.json
	$(COV) html -q -d $(COVERAGE_OUT)/html
	tail -n 1 $(COVERAGE_OUT)/report.txt

# mutate: mutmut over lgl, ocp, the controller/runtime, the plant failsafe and the
# adapters, each with a fast test selection, in copies under $(MUTATE_OUT)/work
# (test/mutate.py); writes mutate.json and survivors.md.
MUTATE_OUT ?= runs/mutate
MUTATE_ARGS ?=
mutate: strength-deps
	nice -n 10 $(BIN)/python test/mutate.py --out $(MUTATE_OUT) $(MUTATE_ARGS)

clean:
	rm -rf $(VENV) build install log *.egg-info .pytest_cache .ruff_cache .hypothesis
