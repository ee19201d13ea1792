# The two commands of the README: `make demo` and `make test`.
PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# Exactly one OpenCV wheel (pyproject.toml): a venv made before that rule may also hold
	# opencv-python-headless, whose files overlap contrib's; drop every OpenCV wheel then, so the
	# install below puts the pinned one back intact.
	if $(BIN)/python -m pip list --format=freeze | grep -qiE '^opencv-(python|python-headless|contrib-python-headless)=='; then \
	  $(BIN)/python -m pip uninstall --quiet -y opencv-python opencv-python-headless \
	    opencv-contrib-python-headless opencv-contrib-python; fi
	$(BIN)/python -m pip install --quiet -e '.[service,detect,test,export]'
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
