# The two set-up commands of the README: `make serve` and `make test`.
# Both create and use the virtual environment in .venv/ at the repository root.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: serve test test-release install install-test browser prometheus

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

# Debian's Prometheus and promtool for tests/e2e/test_prometheus.py, which starts its own server on a
# temporary directory. The package's system service is never started: where no policy-rc.d keeps
# services from starting at install (Docker images ship one), a temporary one does, and its unit is
# disabled. Debian's build has no Kubernetes service discovery: deploy/prometheus/prometheus.yml holds
# none, deploy/prometheus/kubernetes.yml (for upstream builds) does.
POLICY_RC_D ?= /usr/sbin/policy-rc.d
prometheus:
	@command -v prometheus >/dev/null 2>&1 && command -v promtool >/dev/null 2>&1 || { \
		own=; log=$$(mktemp); \
		if [ ! -e $(POLICY_RC_D) ]; then printf '#!/bin/sh\nexit 101\n' >$(POLICY_RC_D) && chmod +x $(POLICY_RC_D) && own=1; fi; \
		{ apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends prometheus; } >$$log 2>&1; \
		rc=$$?; [ -z "$$own" ] || rm -f $(POLICY_RC_D); \
		[ $$rc -ne 0 ] || ! command -v systemctl >/dev/null 2>&1 || systemctl disable prometheus.service >/dev/null 2>&1 || true; \
		[ $$rc -eq 0 ] || cat $$log; rm -f $$log; exit $$rc; }

serve: install
	$(BIN)/gssc serve

# The suite in two runs: two pytest-xdist workers (a module's tests stay on one worker, in order: the
# `xdist_group` each joins, tests/conftest.py; modules in file order, so the long end-to-end ones start
# first instead of ending the run on one worker), then the tests marked `serial` in one process: those
# that bound a wall-clock time, and schemathesis' (one node id for many tests). A single-process run is
# `pytest -m "not release"`.
TEST_WORKERS ?= 2
test: install-test browser prometheus
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	GSSC_REQUIRE_PROMETHEUS=1 $(BIN)/python -m pytest -m "not release and not serial" -n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder
	GSSC_REQUIRE_PROMETHEUS=1 $(BIN)/python -m pytest -m "not release and serial"

# The release tier (docs/contributing.md): the official checkpoints at their full size on the full
# grid (SCPNet, JS3C-Net, the headline refiner in both forms), about 15 minutes on the 2-core CPU.
test-release: install-test
	$(BIN)/python -m pytest -m release
