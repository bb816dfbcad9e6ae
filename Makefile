PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: install test test-slow bench clean

install:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip >/dev/null
	$(BIN)/pip install -e '.[test]'

test:
	$(BIN)/python -m pytest -q

test-slow:
	$(BIN)/python -m pytest -q -m slow

bench:
	$(BIN)/python -m deficit.bench

clean:
	rm -rf $(VENV) build *.egg-info
