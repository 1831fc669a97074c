# One-command set-up + run on a fresh machine. PY may point at another interpreter.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

SUDO ?= $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: setup test lint demo vlfeat

$(BIN)/xres: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(BIN)/xres

setup: $(BIN)/xres

test: setup
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

# the rule set and line length are pyproject.toml's [tool.ruff]
lint: setup
	$(BIN)/ruff check xres tests benchmarks
	$(BIN)/ruff format --check xres tests benchmarks

demo: setup
	$(BIN)/xres sweep

# VLFeat 0.9.21's C library (libvl.so.1), the dense SIFT of InLoc's DensePV as vl_phow computes
# it; optional: without it DensePV uses OpenCV SIFT on a grid (see README, InLoc)
vlfeat:
	@if ldconfig -p 2>/dev/null | grep -q 'libvl\.so\.1'; then echo "libvlfeat1: installed"; \
	elif command -v apt-get >/dev/null; then \
	  $(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq --no-install-recommends libvlfeat1; \
	else echo "note: no apt-get here; DensePV falls back to OpenCV SIFT on a grid"; fi
