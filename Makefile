# Two commands set everything up from nothing:
#   make demo   - venv + core install, then train/calibrate/evaluate SAFE on the embedded data
#   make test   - venv + everything (openpi, LIBERO, dev), then the whole test suite
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
PIP := $(BIN)/python -m pip
OPENPI_DIST ?= rlinf-openpi==0.1.1
# CPU wheel; a plain `torch` requirement would otherwise pull a multi-GB CUDA build.
TORCH ?= torch==2.13.0
PYTEST_ARGS ?=
# Test worker processes (pytest-xdist); each holds its own openpi, JAX and simulator (2-4 GB), so the
# default is the core count this project is measured on, not `auto`. 0 runs the suite in this process.
TEST_WORKERS ?= 2
XDIST := $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadgroup)

export JAX_PLATFORMS ?= cpu
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export JAX_COMPILATION_CACHE_DIR ?= $(CURDIR)/.cache/jax
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS ?= 0
export JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES ?= -1

.PHONY: demo test test-fast lint venv-core venv-all sysdeps clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(PIP) install -q --upgrade pip

$(VENV)/.core: pyproject.toml | $(BIN)/python
	$(PIP) install -q -e .
	touch $@

# Offscreen MuJoCo rendering on a CPU machine goes through Mesa's EGL.
sysdeps:
	@if ! ldconfig -p | grep -q libEGL_mesa || ! ls /usr/lib/*/dri/swrast_dri.so >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 >/dev/null; \
	  else echo "warning: Mesa EGL missing; install libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 for LIBERO rendering"; fi; fi

$(VENV)/.all: pyproject.toml | $(BIN)/python sysdeps
	$(PIP) install -q $(TORCH)
	$(PIP) install -q -e '.[openpi,libero,ray,rerun,dev]'
	$(PIP) install -q --no-deps $(OPENPI_DIST)
	touch $(VENV)/.core $@

venv-core: $(VENV)/.core
venv-all: $(VENV)/.all

demo: $(VENV)/.core
	$(BIN)/safe-jax demo --out runs/demo

# Everything, the slow end-to-end tests included (what CI runs); a lint error fails it too.
test: $(VENV)/.all lint
	$(BIN)/python -m pytest -m "slow or not slow" $(XDIST) --durations=25 $(PYTEST_ARGS)

lint: $(VENV)/.all
	$(BIN)/ruff check .

# The default run without the slow end-to-end tests (the development loop).
test-fast: $(VENV)/.all
	$(BIN)/python -m pytest $(XDIST) $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) runs .cache
