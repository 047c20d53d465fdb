"""End-to-end fixtures: a REAL uvicorn process (``python -m clients.cli serve``) on a free loopback
port, serving a model repository written into a temporary directory.

Use them from any e2e test:

- ``start_service(repository, **settings) -> LiveService``: start a server process with these
  settings (names as in ``service.settings.ServiceSettings``, e.g. ``max_batch_size=2``,
  ``grid_shape=(32, 32, 16)``, ``api_token="secret"``), written to a YAML settings file and passed
  with ``--config``; ``execution_path`` is ``eager`` unless given (``None``: the service's default),
  ``repository=None`` serves the bundled models/zoo; waits until ``/v2/health/ready`` answers 200 (``wait_ready=False`` returns as soon
  as the port answers); ``env={...}`` adds environment variables to the process (the test
  process's own ``GSSC_*`` variables are never passed on, but these are, e.g.
  ``env={"GSSC_VIEWER_DEMO": "1"}``; the demo scenes are off by default in tests). Every process a test module started is stopped (SIGTERM, then SIGKILL) when that module ends, so
  the servers of earlier modules neither hold memory nor take CPU from a later module's timings
  (``live_service``, shared by the session, at session end);
  ``LiveService.stop()`` stops one earlier and returns its exit code. ``grpc=True`` serves the gRPC
  protocol too, on a free port (``settings["grpc_port"]``); it is off otherwise. ``args=(...)`` adds
  command-line arguments after ``--port`` (e.g. ``("--grpc-port", "5001")``).
- ``tiny_repository_full_grid``: a repository at the full 256 x 256 x 32 grid with LMSCNet-SS and the
  narrowest S2D2 (RANDOM weights, see ``tests/support_service.py``), built once per session.
- ``tiny_repository_small_grid``: the same at 32 x 32 x 16 (for load tests; pass
  ``grid_shape=(32, 32, 16)`` to ``start_service``).
- ``live_service``: one shared full-grid server on ``tiny_repository_full_grid`` (session scope).

``LiveService`` has ``url`` (``http://127.0.0.1:PORT``), ``port``, ``repository``, ``settings``,
``log_path`` (the server's stdout/stderr) and ``log()`` to read it when an assertion fails.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from support_servers import READY_TIMEOUT_S, REPO_ROOT, LiveService, free_port, launch_service  # noqa: F401
from support_service import FULL_GRID, MINIMAL_REFINER, SMALL_GRID, build_tiny_repository


@pytest.fixture(scope="session")
def _started_services() -> list[LiveService]:
    """Every server ``start_service`` started, in order."""
    return []


@pytest.fixture(scope="session")
def start_service(tmp_path_factory, _started_services):
    def start(
        repository: Path | None,
        *,
        wait_ready: bool = True,
        env: dict | None = None,
        grpc: bool = False,
        args: tuple[str, ...] = (),
        **settings,
    ) -> LiveService:
        service = launch_service(
            repository, tmp_path_factory.mktemp("service"), env=env, grpc=grpc, args=args, **settings
        )
        _started_services.append(service)
        service.wait_ready(require_ready=wait_ready)
        return service

    yield start
    for service in _started_services:
        service.stop(timeout_s=10)


@pytest.fixture(scope="module", autouse=True)
def _stop_the_modules_services(_started_services):
    """At the end of each test module, stop the servers it started (all but the session-shared ones)."""
    before = len(_started_services)
    yield
    for service in _started_services[before:]:
        if not service.shared:
            service.stop(timeout_s=10)


@pytest.fixture(scope="session")
def tiny_repository_full_grid(tmp_path_factory) -> Path:
    return build_tiny_repository(tmp_path_factory.mktemp("repo-full"), FULL_GRID, refiner_overrides=MINIMAL_REFINER)


@pytest.fixture(scope="session")
def tiny_repository_small_grid(tmp_path_factory) -> Path:
    return build_tiny_repository(tmp_path_factory.mktemp("repo-small"), SMALL_GRID)


@pytest.fixture(scope="session")
def live_service(start_service, tiny_repository_full_grid) -> LiveService:
    service = start_service(tiny_repository_full_grid, warmup_runs=0, torch_threads=2)
    service.shared = True
    return service
