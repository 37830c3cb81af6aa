# Two commands: `make demo` (a synthetic 3 m inspection through the whole pipeline) and
# `make test`. Each creates .venv if missing and installs the project into it (again
# whenever pyproject.toml changes). `make bench` runs the unroll benchmark, `make clean`
# removes .venv and the demo's output.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_OUT ?= demo-out
PYTEST_ARGS ?=
# Test processes (pytest-xdist, whole files per worker); 0 runs the suite in this process.
TEST_WORKERS ?= 2

.PHONY: demo test bench install clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/sewer-jax demo --out $(DEMO_OUT)

test: $(STAMP)
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile $(PYTEST_ARGS)

bench: $(STAMP)
	$(BIN)/python benchmarks/unroll.py --json benchmarks/results/unroll.json

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache
