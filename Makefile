# Two entry points: `make demo` and `make test`. Each sets up what it needs on a
# fresh Debian 12 machine (system packages, .venv, pinned deps, Anny cache) and
# skips every step that is already done.
PY      := python3.11
VENV    := .venv
BIN     := $(VENV)/bin
APT_PKGS := libosmesa6 libusb-1.0-0 libgl1 libegl1 libglu1-mesa
STAMP_APT  := $(VENV)/.apt-ok
STAMP_DEPS := $(VENV)/.deps-ok
STAMP_ANNY := $(VENV)/.anny-ok
export MUJOCO_GL ?= osmesa
# One thread per process: the regression baseline was recorded so, and on 2 cores the
# fits run faster single-threaded.
export OMP_NUM_THREADS ?= 1
export PYOPENGL_PLATFORM ?= osmesa

.PHONY: setup test test-fast demo bench notebooks clean

setup: $(STAMP_ANNY)

$(STAMP_APT):
	@missing=""; for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then echo "[setup] installing Debian packages:$$missing"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; fi
	@mkdir -p $(VENV) && touch $@

$(STAMP_DEPS): pyproject.toml examples/my_method/pyproject.toml $(STAMP_APT)
	@echo "[setup] creating $(VENV) and installing pinned dependencies"
	@[ -x $(BIN)/python ] || $(PY) -m venv $(VENV)
	@$(BIN)/pip install -q --upgrade pip
	@$(BIN)/pip install -q torch==2.13.0
	@$(BIN)/pip install -q -e '.[dev,elastic]'
	@$(BIN)/pip install -q --no-deps -e examples/my_method
	@$(BIN)/pip install -q --no-deps pyrender==0.1.45
	@touch $@

$(STAMP_ANNY): $(STAMP_DEPS)
	@$(BIN)/python -m mcd.body.cache
	@touch $@

test: setup
	@$(BIN)/python -m pytest -q
	@$(BIN)/mcd regress

test-fast: setup
	@$(BIN)/python -m pytest -q -m 'not slow and not benchmark'

demo: setup
	@$(BIN)/mcd demo

# Execute the walkthrough notebooks in place (small settings), to commit them with their figures.
notebooks: setup
	@$(BIN)/python notebooks/execute.py

bench: setup
	@for f in benchmarks/bench_*.py; do echo "== $$f"; $(BIN)/python $$f || exit 1; done
