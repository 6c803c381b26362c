# Entry points (docs/design.md): make setup | make test | make demo | make openapi
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test demo openapi

setup: $(STAMP)

# The project installs from pyproject.toml, editable, with every optional group
# (dev = infer + synth + train + the test tools). torch==2.13.0 is pinned in the
# train group (a CPU build where the machine provides one). Re-installs when
# pyproject.toml or a requirements file (the Dockerfiles' input) changes.
$(STAMP): pyproject.toml requirements/*.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $@

test: setup
	scripts/ensure_redis.sh
	$(PY) -m pytest
	scripts/schemathesis_infer.sh

demo: setup
	scripts/ensure_redis.sh
	$(PY) -m scripts.demo $(DEMO_ARGS)

openapi: setup
	$(PY) -m scripts.gen_openapi
