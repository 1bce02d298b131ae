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

# The main job: the paper's experiment on the embedded synthetic world (17-18 minutes on 2 cores on a fresh clone, measured; more on slow days).
demo: $(VENV)/.installed
	$(VENV)/bin/radocc demo --out outputs/demo

# The renderer benchmark (about 4 minutes on a 2-core CPU, 6 GB for the naive baseline).
bench: $(VENV)/.installed
	$(PY) benchmarks/render.py --json benchmarks/results/render.json

test: $(VENV)/.installed
	$(PY) -m pytest -q --durations=15

