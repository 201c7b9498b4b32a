# Two entry points on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-quick venv clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

# Test files run in parallel, one worker per core (at most 4); a file's tests stay on one
# worker so that module fixtures are built once. TEST_WORKERS=0 runs in this process.
TEST_WORKERS ?= auto
PYTEST := JAX_PLATFORMS=cpu $(BIN)/python -m pytest -n $(TEST_WORKERS) --maxprocesses 4 --dist loadfile --no-loadscope-reorder

test: $(STAMP)
	$(PYTEST) --durations=15

test-quick: $(STAMP)
	$(PYTEST) -m "not slow" --durations=10

demo: $(STAMP)
	JAX_PLATFORMS=cpu $(BIN)/gtrl demo --out runs/demo

clean:
	rm -rf $(VENV) runs
