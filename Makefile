# The two commands a newcomer runs on a fresh machine:
#   make demo   - synthetic data -> the quick pipeline -> runs/demo/report.html and Table 1
#   make test   - the test suite (it builds the documentation too: tests/test_docs.py)
# and the manual: make docs -> docs/_build/html/index.html
# Both create the virtual environment .venv and install what is missing.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test test-fast venv clean bench chromium docs

# every package at the version of constraints.txt (the library's own requirements stay ranges)
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# CPU build of PyTorch (an unpinned torch would pull a multi-GB CUDA build on Linux)
	$(PY) -m pip install --quiet -c constraints.txt "torch==2.13.0"
	$(PY) -m pip install --quiet -c constraints.txt -e ".[test,docs]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/qguide demo --out runs/demo

# the report test renders in headless Chromium (Debian's package); installed here when missing
chromium:
	@command -v chromium >/dev/null 2>&1 || { command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ] && \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) || \
	  echo "chromium not installed: the browser test will be skipped"; }

# one worker process per core, at most 4 (pytest-xdist; each builds its own tiny runs), each test file
# in one worker (its fixtures built once)
XDIST  := -n auto --maxprocesses 4 --dist loadfile

test: $(STAMP) chromium
	$(PY) -m pytest tests src/qguide $(XDIST)

# the same without the end-to-end pipeline runs (marked slow): a developer's quick loop
test-fast: $(STAMP)
	$(PY) -m pytest tests src/qguide -m "not slow" $(XDIST)

# the manual: docs/*.md and the API reference generated from the docstrings; a warning fails the build
docs: $(STAMP)
	$(PY) -m sphinx -W --keep-going -b html docs docs/_build/html
	@echo "docs/_build/html/index.html"

bench: $(STAMP)
	$(PY) benchmarks/bench_gaussian.py

clean:
	rm -rf $(VENV) runs docs/_build docs/reference/api
