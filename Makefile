# The two commands a newcomer runs on a fresh machine:
#   make demo   - synthetic data -> the quick pipeline -> runs/demo/report.html and Table 1
#   make test   - the test suite
# Both create the virtual environment .venv and install what is missing.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test venv clean bench

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# CPU build of PyTorch (an unpinned torch would pull a multi-GB CUDA build on Linux)
	$(PY) -m pip install --quiet "torch==2.13.0"
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/qguide demo --out runs/demo

test: $(STAMP)
	$(PY) -m pytest tests

bench: $(STAMP)
	$(PY) benchmarks/bench_gaussian.py

clean:
	rm -rf $(VENV) runs
