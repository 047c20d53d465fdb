# The two set-up commands of the README: `make serve` and `make test`.
# Both create and use the virtual environment in .venv/ at the repository root.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: serve test install install-test browser

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

install: $(BIN)/python
	$(BIN)/pip install -q -e .

# The second line installs the real Triton Inference Server for tests/e2e/test_triton_server.py:
# nvidia-pytriton ships the tritonserver binary (2.51) and its Python backend. It declares numpy<2
# for its own Python client, which the tests never import; --no-deps keeps this project's numpy 2
# (the model passes tensors by DLPack, which works under numpy 2), so it cannot join the extras.
install-test: $(BIN)/python
	$(BIN)/pip install -q -e '.[test]'
	$(BIN)/pip install -q --no-deps 'nvidia-pytriton==0.7.0'

# Debian's Chromium for the viewer's browser test (Playwright drives it; no browser download).
browser:
	@command -v chromium >/dev/null 2>&1 || (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null)

serve: install
	$(BIN)/gssc serve

test: install-test browser
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest
