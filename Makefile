# The two commands of the README: `make demo` and `make test`.
PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	# Project Aria's reader, without its viewer stack (rerun/jupyter need numpy 2, which
	# mediapipe's hand models cannot have); its core reader runs on numpy 1.26.
	$(BIN)/python -m pip install --quiet --no-deps projectaria-tools==2.3.0
	touch $(STAMP)

install: $(STAMP)

## The main job on the embedded default (no servers).
demo: $(STAMP)
	$(BIN)/megovista demo demo/

## The whole test suite.
test: $(STAMP)
	$(BIN)/python -m pytest

clean:
	rm -rf $(VENV) demo
