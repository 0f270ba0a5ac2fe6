# Two commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

# Rendering (mujoco.Renderer): EGL where there is a GPU, OSMesa (software, CPU) elsewhere; a
# MUJOCO_GL already in the environment wins. mujoco reads it at import, so it is exported here.
MUJOCO_GL ?= $(if $(wildcard /dev/nvidia0),egl,osmesa)
ifneq ($(filter egl osmesa,$(MUJOCO_GL)),)
PYOPENGL_PLATFORM ?= $(MUJOCO_GL)
export PYOPENGL_PLATFORM
endif
export MUJOCO_GL

.PHONY: demo test install clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	# openpi's client (tests/test_pipeline.py serves it) pins numpy<2, which jax cannot run on;
	# its client modules run on numpy 2, so it comes without its pins (its imports are in [test]).
	$(BIN)/python -m pip install -q --no-deps 'openpi-client==0.1.2'
	@ldconfig -p 2>/dev/null | grep -q libOSMesa || { \
	  if ! command -v apt-get >/dev/null; then \
	    echo "note: libOSMesa not found and no apt-get: install OSMesa for CPU rendering (or use MUJOCO_GL=egl on a GPU)"; \
	  elif [ "$$(id -u)" != 0 ]; then \
	    echo "note: libOSMesa not found; CPU rendering needs it: sudo apt-get install -y libosmesa6"; \
	  else \
	    apt-get install -y -q libosmesa6 || { apt-get update -q && apt-get install -y -q libosmesa6; } || \
	      echo "note: could not install libosmesa6; CPU rendering will be unavailable"; \
	  fi; }
	touch $(STAMP)

install: $(STAMP)

# The main job on its embedded defaults.
demo: $(STAMP)
	$(BIN)/python -m experiments.demo

test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup --no-loadscope-reorder --durations=25

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
