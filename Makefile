# Two commands do everything on a fresh machine:
#   make run    -- create .venv, install, run the main job on its built-in defaults
#   make test   -- create .venv, install, and check everything CI checks: the reference site builds with no
#                  warning (tools/build-docs), the wheel installs and runs outside the repository
#                  (tools/check-wheel), a fast subset passes on the lowest versions pyproject.toml claims
#                  (tools/check-min-versions, in .venv-min), then the whole test suite (last, so that its
#                  summary closes the output); a headless Chromium is installed first where possible
#                  (tools/ensure-chromium) for the report's browser test
#   make docs   -- the reference site into site/ alone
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
	tools/ensure-chromium
	tools/build-docs $(VENV)
	tools/check-wheel
	tools/check-min-versions
	$(PY) -m pytest $(PYTEST_ARGS)

docs: $(STAMP)
	tools/build-docs $(VENV)

clean:
	rm -rf $(VENV) .venv-min .cache
