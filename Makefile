# Two commands (README): `make demo` runs the main job, `make test` runs the tests.
# Both create .venv and install the pinned environment on first use.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: demo test bench install

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $@

install: $(VENV)/.installed

# Until `radocc demo` exists (issue [demo]), the main job is the renderer benchmark.
demo: $(VENV)/.installed
	$(PY) benchmarks/render.py --json benchmarks/results/render.json

test: $(VENV)/.installed
	$(PY) -m pytest -q

bench: demo
