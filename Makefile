# The two set-up commands of the README: `make demo` (main job) and `make test` (test suite).
# Each creates the virtual environment it needs on first use. `make test` also installs
# Debian's chromium (target `chromium`) when it is missing: the browser test of the Mission
# Control dashboard (tests/test_dashboard_browser.py) drives it through the PyPI `playwright`
# package, because `playwright install` (Playwright's own browser download) fails here.
# It runs apt-get as root, or through sudo otherwise; set STIGMAX_SKIP_BROWSER=1 to skip it
# (and the browser test) on a machine without either.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: demo test lint bench-sim bench venv chromium

venv: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e ".[dev]"
	touch $@

demo: $(VENV)/.installed
	$(BIN)/stigmax demo

CHROMIUM ?= /usr/bin/chromium
APT_INSTALL := env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium

# Idempotent and silent when chromium is already there; `apt-get update` only when the first
# install fails (a fresh machine has no package lists).
chromium:
	@if [ -x "$(CHROMIUM)" ] || command -v chromium >/dev/null 2>&1 || [ "$$STIGMAX_SKIP_BROWSER" = 1 ]; then exit 0; fi; \
	if [ "$$(id -u)" = 0 ]; then SUDO=; \
	elif command -v sudo >/dev/null 2>&1; then SUDO=sudo; \
	else echo "make: chromium is missing and this is neither root nor has sudo; install it with 'apt-get install chromium' (Debian) or set STIGMAX_SKIP_BROWSER=1 to skip the browser test" >&2; exit 1; fi; \
	if ! command -v apt-get >/dev/null 2>&1; then echo "make: chromium is missing and apt-get is not available; install chromium (expected at $(CHROMIUM)) or set STIGMAX_SKIP_BROWSER=1" >&2; exit 1; fi; \
	echo "installing Debian chromium for the dashboard browser test..."; \
	$$SUDO $(APT_INSTALL) >/dev/null 2>&1 || { $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get update -qq && $$SUDO $(APT_INSTALL); } || \
	{ echo "make: could not install chromium with apt-get" >&2; exit 1; }; \
	[ -x "$(CHROMIUM)" ] || command -v chromium >/dev/null 2>&1 || { echo "make: chromium still missing after apt-get" >&2; exit 1; }

# --dist loadgroup keeps each xdist_group (tests sharing compiled envs or a trained run) on one worker.
test: $(VENV)/.installed chromium
	$(BIN)/pytest -q -n 2 --dist loadgroup

lint: $(VENV)/.installed
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/lint-imports

bench-sim: $(VENV)/.installed
	$(BIN)/python benchmarks/bench_sim.py

# The one-pass throughput tables (benchmarks/results/throughput.{json,md}): every scenario, the bare
# kernel (../shared/bench), the peers (venvs made outside the repo by benchmarks/peers/install.py)
# and every training preset. JAXMARL_REPO: a JaxMARL checkout, for its MAPPO-RNN baseline.
# `make bench BENCH_ARGS=--quick` checks the pass end to end in minutes (its numbers mean nothing).
JAXMARL_REPO ?=
BENCH_ARGS ?=
bench: $(VENV)/.installed
	$(BIN)/python benchmarks/peers/install.py
	$(BIN)/python benchmarks/throughput.py $(if $(JAXMARL_REPO),--jaxmarl-repo $(JAXMARL_REPO)) $(BENCH_ARGS)
