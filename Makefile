# Two commands do everything on a fresh machine:
#   make run    -- create .venv, install, run the main job on its built-in defaults
#   make test   -- create .venv, install, run the whole test suite, then a fast subset on the lowest
#                  versions pyproject.toml claims (tools/check-min-versions, in .venv-min)
#   make docs   -- the reference site into site/, warnings as errors (tools/build-docs)
PYTHON ?= $(shell tools/find-python)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test install docs clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(VENV)/bin/hhmm-fi run $(ARGS)

test: $(STAMP)
	$(PY) -m pytest $(PYTEST_ARGS)
	tools/check-min-versions

docs: $(STAMP)
	tools/build-docs $(VENV)

clean:
	rm -rf $(VENV) .venv-min .cache
