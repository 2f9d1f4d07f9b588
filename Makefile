# `make test` and `make demo` are the two set-up commands: each creates .venv when missing
# (torch==2.13.0 first, so pip never pulls a CUDA build), installs the package, then runs.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.installed

.PHONY: test lint demo install bench bench-quick clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip

$(STAMP): $(PY) setup.py
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q tests

# ruff (ruff.toml: pyflakes, pycodestyle, import order); .ci/run runs it before the tests.
lint: $(STAMP)
	$(VENV)/bin/ruff check .

demo: $(STAMP)
	$(VENV)/bin/tagavlm demo

# The full benchmark runs (minutes; tables in the README); bench-quick is the CI smoke of every one.
bench: $(STAMP)
	@for script in benchmarks/*.py; do [ "$$script" = benchmarks/gpu_check.py ] && continue; \
		echo "== $$script"; $(PY) $$script || exit 1; done

# Every benchmark in its --quick mode (tiny sizes, the same code paths; tests/test_benchmarks.py runs them too).
bench-quick: $(STAMP)
	@for script in benchmarks/*.py; do echo "== $$script --quick"; $(PY) $$script --quick || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info
