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

test: $(STAMP)
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest --durations=15

test-quick: $(STAMP)
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest -m "not slow" --durations=10

demo: $(STAMP)
	JAX_PLATFORMS=cpu $(BIN)/gtrl demo --out runs/demo

clean:
	rm -rf $(VENV) runs
