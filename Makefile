# The two commands a newcomer runs: `make run` and `make test` (see README.md).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
# The browser tests drive Debian's Chromium (Playwright never downloads a browser here).
CHROMIUM ?= /usr/bin/chromium
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

# pytest-xdist workers: 0 runs the tests in-process, one after another (the default, what
# CI runs). `make test PYTEST_WORKERS=3` takes 13-15 min instead of 21 on two cores
# (tests/conftest.py groups the tests: a file whole on one worker, every browser test on
# one), but beside three workers on two cores (load 7) a test with a wall-clock deadline
# fails now and then: see the README's Development section. Either way the tests marked
# `alone` (the bus over a pty, the wall clock's sleeps, the end-to-end consoles that must
# stop within seconds) run after the rest, by themselves.
PYTEST_WORKERS ?= 0

.PHONY: run test lint typecheck pytest bench clean

$(STAMP): pyproject.toml setup.py
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,cluster,bench]'
	touch $(STAMP)

# Warm-up before the console or the tests: the simulator's numba kernels compiled and
# cached (≈ 37 s cold), and the project's bytecode (a Python started with
# PYTHONDONTWRITEBYTECODE=1, as on this CI, would compile every module at every start:
# 0.25 s of each console, CLI and test subprocess).
WARM := $(BIN)/python -m compileall -q controller hardware server && $(BIN)/python -m hardware.warm

run: $(STAMP)
	$(WARM)
	$(BIN)/roboship serve

test: lint typecheck pytest

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(STAMP)
	$(BIN)/mypy

pytest: $(STAMP) $(CHROMIUM)
	$(WARM)
	ROBOSHIP_CHROMIUM=$(CHROMIUM) $(BIN)/pytest -n $(PYTEST_WORKERS) --dist loadgroup -m "not alone"
	ROBOSHIP_CHROMIUM=$(CHROMIUM) $(BIN)/pytest -m alone

$(CHROMIUM):
	@echo "Installing Debian's chromium package for the browser tests"
	$(SUDO) apt-get install -y -q chromium || ($(SUDO) apt-get update -q && $(SUDO) apt-get install -y -q chromium)

bench: $(STAMP)
	$(BIN)/python bench/bench_sim.py
	$(BIN)/python bench/bench_campaign.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
