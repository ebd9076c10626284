# The two commands a newcomer runs on a fresh machine:
#   make demo   - synthetic data -> the quick pipeline -> runs/demo/report.html and Table 1
#   make test   - the test suite
# Both create the virtual environment .venv and install what is missing.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test venv clean bench chromium

# every package at the version of constraints.txt (the library's own requirements stay ranges)
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# CPU build of PyTorch (an unpinned torch would pull a multi-GB CUDA build on Linux)
	$(PY) -m pip install --quiet -c constraints.txt "torch==2.13.0"
	$(PY) -m pip install --quiet -c constraints.txt -e ".[test]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/qguide demo --out runs/demo

# the report test renders in headless Chromium (Debian's package); installed here when missing
chromium:
	@command -v chromium >/dev/null 2>&1 || { command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ] && \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) || \
	  echo "chromium not installed: the browser test will be skipped"; }

test: $(STAMP) chromium
	$(PY) -m pytest tests src/qguide

bench: $(STAMP)
	$(PY) benchmarks/bench_gaussian.py

clean:
	rm -rf $(VENV) runs
