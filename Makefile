# Entry points (docs/design.md): make setup | make test | make demo | make openapi
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test demo openapi

setup: $(STAMP)

# The services' dependencies install first from the hashed lock
# (requirements/lock/services.txt, compiled from the >= ranges of
# requirements/synth.txt and infer.txt); then the project installs from
# pyproject.toml, editable, with every optional group (dev = infer + synth +
# train + the test tools), which adds torch==2.13.0 (pinned in the train group,
# a CPU build where the machine provides one) and the test tools. Re-installs
# when pyproject.toml, a requirements file or a lock changes.
$(STAMP): pyproject.toml requirements/*.txt requirements/lock/*.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet --require-hashes -r requirements/lock/services.txt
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
