"""A bounded schemathesis run over the app's OpenAPI schema (in-process, tiny random-weight models on
a 32 x 32 x 16 grid): whatever the generated request, the answer is never a 5xx server error."""

from __future__ import annotations

import logging

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error

from service.app import create_app
from service.log_settings import LOGGERS
from service.settings import ServiceSettings
from support_service import SMALL_GRID, build_tiny_repository, wait_until_ready

# Building the app reads no models (that happens in its lifespan), so the schema is known at import.
# one node id for every operation's test: pytest-xdist's module scheduling would run one (tests/conftest.py)
pytestmark = pytest.mark.serial
schema = schemathesis.openapi.from_dict(create_app(ServiceSettings(grid_shape=SMALL_GRID)).openapi())


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    repository = build_tiny_repository(tmp_path_factory.mktemp("repo"), SMALL_GRID)
    app = create_app(
        ServiceSettings(
            model_repository=repository,
            grid_shape=SMALL_GRID,
            warmup_runs=0,
            max_body_bytes=64 * 1024,
            max_decompressed_bytes=64 * 1024,
            max_steps=2,
        )
    )
    levels = {name: logging.getLogger(name).level for name in LOGGERS}
    try:
        with TestClient(app, base_url="http://localhost", raise_server_exceptions=False) as c:
            wait_until_ready(c)
            yield c
    finally:  # a generated POST /v2/logging changes the process's log level: put it back
        for name, level in levels.items():
            logging.getLogger(name).setLevel(level)


SEEN: dict[str, set[int]] = {}


@schema.parametrize()
@settings(max_examples=12, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_no_generated_request_gets_a_server_error(case, client):
    kwargs = case.as_transport_kwargs(base_url="http://localhost")
    if not kwargs.get("cookies"):
        kwargs.pop("cookies", None)
    response = client.request(**kwargs)
    SEEN.setdefault(case.formatted_path, set()).add(response.status_code)
    case.validate_response(response, checks=[not_a_server_error])
    assert response.status_code < 500, (case.method, case.formatted_path, response.status_code, response.text[:500])
    if response.status_code >= 400:
        assert "error" in response.json(), response.text[:300]
