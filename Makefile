# bubblebox — `make demo` and `make test` work on a fresh Debian 12 machine from nothing.
# A second run is fast: apt is checked with dpkg-query, the venv is rebuilt only when pyproject.toml changes.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.bubblebox-installed
PYTEST_ARGS ?= -n 2 --dist loadgroup
MRCAL_VERSION ?= 2.5.2.post1

.PHONY: all setup apt venv firmware lint test test-python test-firmware demo bench clean distclean

all: setup

setup: apt venv firmware

apt:
	@bash tools/install-apt.sh

venv: $(STAMP)

$(STAMP): pyproject.toml tools/find-python312.sh | apt
	@set -e; if [ ! -x $(PY) ]; then \
	  py=$$(bash tools/find-python312.sh); echo "venv: creating $(VENV) with $$py"; \
	  "$$py" -m venv $(VENV); fi
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test,cameras,cluster]'
	$(PY) -m pip install -q --no-deps mrcal==$(MRCAL_VERSION)
	$(PY) -c 'import numpy, scipy, cv2, mrcal, serial, gi, distributed; print("venv ok: numpy", numpy.__version__, "cv2", cv2.__version__, "mrcal ok")'
	@touch $(STAMP)

firmware: apt
	@if [ -f firmware/Makefile ]; then $(MAKE) -s -C firmware all; fi

test-firmware: firmware
	@if [ -f firmware/Makefile ]; then $(MAKE) -s -C firmware test; fi

test-python: setup
	$(PY) -m pytest $(PYTEST_ARGS) tests

lint: venv
	$(VENV)/bin/ruff check .

test: lint test-firmware test-python

demo: setup
	$(VENV)/bin/bubblebox-cal demo --out demo-output

bench: setup
	$(PY) -m pip install -q -e '.[bench]'
	$(PY) benchmarks/run_all.py

clean:
	rm -rf demo-output .pytest_cache build *.egg-info
	@if [ -f firmware/Makefile ]; then $(MAKE) -s -C firmware clean; fi

distclean: clean
	rm -rf $(VENV)
