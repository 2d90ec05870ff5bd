# ugm: two commands for a new user on a fresh machine.
#   make demo   set up everything, then run the main job on the embedded default (no data needed)
#   make test   set up everything, then run the test suite
# Setup is skipped when already done (stamp files in .venv/).

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
SUDO   := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
STAMP_RUN  := $(VENV)/.ugm-run
STAMP_DEV  := $(VENV)/.ugm-dev
STAMP_SYS  := $(VENV)/.ugm-sys
OUT ?= out/demo

.PHONY: demo test lint setup setup-dev sysdeps bench clean help

help:
	@echo "make demo   - set up, then run the end-to-end demo into $(OUT)"
	@echo "make test   - set up, then run the tests"
	@echo "make lint   - ruff (lint, format) and the import-layer contracts"
	@echo "make bench  - run the benchmarks into out/bench"

# System libraries: open3d needs libusb-1.0; the browser test needs chromium.
$(STAMP_SYS): | $(VENV)/bin/python
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  echo "installing libusb-1.0-0 (needed by open3d)"; \
	  $(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq libusb-1.0-0 >/dev/null; fi
	@touch $@

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip

$(STAMP_RUN): pyproject.toml $(STAMP_SYS)
	$(PIP) install -q -e .
	@echo "compiling the alignment's inner loops (numba, cached on disk)"
	@$(PY) -m alignment.kernels
	@touch $@

$(STAMP_DEV): pyproject.toml $(STAMP_RUN)
	$(PIP) install -q -e '.[dev]'
	@bash .ci/browser-deps
	@touch $@

setup: $(STAMP_RUN)
setup-dev: $(STAMP_DEV)

demo: $(STAMP_RUN)
	$(VENV)/bin/ugm demo --out $(OUT)

test: $(STAMP_DEV)
	$(VENV)/bin/pytest

# Style and layering: ruff (lint + format) and the import contracts of pyproject.toml (import-linter).
lint: $(STAMP_DEV)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/lint-imports

bench: $(STAMP_RUN)
	$(VENV)/bin/ugm bench align --samples 300 --seed 0 --out out/bench/align

clean:
	rm -rf out .pytest_cache
