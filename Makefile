# Entry points (docs/design.md): make setup | make test | make demo
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test demo openapi

setup: $(STAMP)

# Re-install when any requirements file changes. torch==2.13.0 is pinned in
# requirements/train.txt (a CPU build where the machine provides one).
$(STAMP): requirements/*.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements/dev.txt
	touch $@

test: setup
	scripts/ensure_redis.sh
	$(PY) -m pytest
	scripts/schemathesis_infer.sh

demo: setup
	scripts/ensure_redis.sh
	$(PY) -m scripts.demo $(DEMO_ARGS)

openapi: setup
	$(PY) scripts/gen_openapi.py
