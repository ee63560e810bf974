# Two commands for a newcomer on a fresh machine:
#   make demo   -- set everything up (.venv) and run the main job
#   make test   -- set everything up (.venv) and run the whole test suite
# and the documentation:
#   make docs       -- the HTML site in docs/_build/html (the tutorials with their committed outputs)
#   make docs-fast  -- the same, executing the tutorials again with the tests' small budget (CI)
#   make notebooks  -- execute the tutorials in full mode and store their outputs in tutorials/*.ipynb
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DOCS_STAMP := $(VENV)/.installed-docs
SPHINX := $(PY) -m sphinx -b html -W --keep-going -q docs docs/_build/html

.PHONY: demo test bench setup clean docs docs-fast notebooks

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e ".[dev]"
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/torchrl-nsd detect --out runs/demo

test: $(STAMP)
	$(PY) -m pytest

$(DOCS_STAMP): $(STAMP)
	$(PY) -m pip install --quiet -c constraints.txt -e ".[dev,docs]"
	touch $(DOCS_STAMP)

docs: $(DOCS_STAMP)
	$(SPHINX)

docs-fast: $(DOCS_STAMP)
	NSD_DOCS_EXECUTE=1 NSD_TUTORIAL_FAST=1 $(SPHINX) -E

notebooks: $(DOCS_STAMP)
	$(PY) docs/execute_tutorials.py tutorials/[0-9]*.ipynb

bench: $(STAMP)
	$(PY) benchmarks/bench_detection.py
	$(PY) benchmarks/bench_training_iteration.py

clean:
	rm -rf $(VENV) runs results docs/_build docs/jupyter_execute
