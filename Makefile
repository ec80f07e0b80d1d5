# convoy-relay: two commands a newcomer needs -- `make demo` and `make test`.
SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test lint typecheck unit bench venv board-venv board-check system-deps clean

venv: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	@echo ">> creating $(VENV) with $(PYTHON) and pinned dependencies (first run only)"
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PY) -m pip install -q --upgrade pip
	@$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	@touch $(STAMP)

# Debian packages some tests need (headless Chromium for the monitor test). Root only;
# elsewhere the browser test is skipped with its reason.
system-deps:
	@if [ ! -x /usr/bin/chromium ] && [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo ">> installing Debian chromium for the operator-monitor browser test"; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
	    || echo "!! chromium install failed: the browser test will be skipped"; \
	fi

lint: $(STAMP)
	$(VENV)/bin/ruff check companion gcs_bridge sim tests
	$(VENV)/bin/mypy

# The suite without the board venv build, for quick local runs.
unit: $(STAMP)
	$(PY) -m pytest -q

# The whole suite, including the real board-only venv build (CONVOY_BOARD_CHECK=1).
test: $(STAMP) system-deps lint
	CONVOY_BOARD_CHECK=1 $(PY) -m pytest -q -p no:cacheprovider

bench: $(STAMP)
	$(PY) -m sim.bench

# The board install for real: a fresh venv with the base package only (needs PyPI or pip's
# cache; 30-70 s), then that the aarch64 wheels of the pinned board deps exist on PyPI.
board-check: $(STAMP)
	CONVOY_BOARD_CHECK=1 $(PY) -m pytest -q -p no:cacheprovider tests/test_board_install_venv.py tests/test_board_install_isolation.py
	@d=$$(mktemp -d) && $(PY) -m pip download -q --only-binary=:all: --python-version 3.11 --implementation cp \
	  --platform manylinux_2_28_aarch64 --platform manylinux2014_aarch64 -c constraints.txt -d $$d \
	  numpy scipy casadi pymavlink eclipse-zenoh pyserial && ls $$d && rm -rf $$d && echo ">> aarch64 wheels: all found"

demo: $(STAMP)
	$(VENV)/bin/relay-sim demo

clean:
	rm -rf $(VENV) build bench-results .pytest_cache .mypy_cache .ruff_cache
