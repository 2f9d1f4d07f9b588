# `make test` and `make demo` are the two set-up commands: each creates .venv when missing
# (torch==2.13.0 first, so pip never pulls a CUDA build), installs the package, then runs.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.installed

.PHONY: test demo install bench bench-quick clean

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

demo: $(STAMP)
	$(VENV)/bin/tagavlm demo

bench: $(STAMP)
	$(PY) benchmarks/harness.py
	$(PY) benchmarks/star_attention.py
	$(PY) benchmarks/agent_step.py

# Every benchmark in its --quick mode (tiny sizes, the same code paths; tests/test_benchmarks.py runs them too).
bench-quick: $(STAMP)
	@for script in benchmarks/*.py; do echo "== $$script --quick"; $(PY) $$script --quick || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info
