# Every target installs what it needs first: a fresh clone needs no other step.
# On a machine whose Python already has the packages (the GPU image plus .whl wheels):
#   make train NO_INSTALL=1 PY=python3
VENV ?= .venv
PY ?= $(VENV)/bin/python
EXP ?= paper
ARGS ?=
INSTALL := $(if $(NO_INSTALL),,install)
# With an NVIDIA driver present, also jax's CUDA plugin and warp-lang (the `gpu` extra).
EXTRAS ?= test,lint$(if $(shell command -v nvidia-smi 2>/dev/null),$(comma)gpu)
comma := ,

.PHONY: install lint test train eval bench scene clean

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml constraints.txt
	python3 -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q --upgrade pip
	$(VENV)/bin/python -m pip install -q -c constraints.txt -e ".[$(EXTRAS)]"
	touch $@

lint: $(INSTALL)
	$(PY) -m ruff check --no-cache .

test: $(INSTALL)
	JAX_PLATFORMS=cpu $(PY) -m pytest -q --durations=15 tests

train: $(INSTALL)
	$(PY) -m detumble_jax.train --exp $(EXP) $(ARGS)

eval: $(INSTALL)
	$(PY) -m detumble_jax.eval $(ARGS)

bench: $(INSTALL)
	$(PY) -m tools.bench $(ARGS)

scene: $(INSTALL)
	$(PY) tools/build_scene.py

clean:
	rm -rf $(VENV) .pytest_cache
