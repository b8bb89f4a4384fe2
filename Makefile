# Two commands from a fresh clone:
#   make demo   - installs greedygp into .venv and runs examples/demo.py (PR2 arm: ME vs random vs SoD)
#   make test   - installs greedygp with its test extras into .venv and runs the tests
# and, for CI: make docs (the API reference, docs/api/_build/html), make typecheck (mypy)
PYTHON ?= python3
VENV   ?= .venv
EXTRAS ?= test,robot,bench,docs,dask

.PHONY: demo test install lint docs typecheck clean

$(VENV)/.installed-$(EXTRAS): pyproject.toml setup.py
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q --upgrade pip
	$(VENV)/bin/python -m pip install -q -e ".[$(EXTRAS)]"
	touch $@

install: $(VENV)/.installed-$(EXTRAS)

demo: install
	$(VENV)/bin/python -m examples.demo

test: install
	$(VENV)/bin/python -m pytest -q -m "not slow"

docs: install
	$(VENV)/bin/sphinx-build -W --keep-going -q -b html docs/api docs/api/_build/html
	@echo "API reference: docs/api/_build/html/index.html"

typecheck: install
	$(VENV)/bin/mypy

lint: install
	$(VENV)/bin/ruff check src tests benchmarks examples

clean:
	rm -rf $(VENV) build *.egg-info src/*.egg-info docs/api/_build
