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
  ``env={"GSSC_VIEWER_DEMO": "1"}``; the demo scenes are off by default in tests). Every process started is stopped (SIGTERM, then SIGKILL) at session end;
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

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest
import yaml

from support_service import FULL_GRID, MINIMAL_REFINER, SMALL_GRID, build_tiny_repository

REPO_ROOT = Path(__file__).resolve().parents[2]
READY_TIMEOUT_S = float(
    os.environ.get("GSSC_TEST_READY_TIMEOUT_S", "600")
)  # a cold compile of the default path took > 240 s on a loaded machine


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class LiveService:
    url: str
    port: int
    repository: Path | None
    settings: dict
    log_path: Path
    process: subprocess.Popen = field(repr=False)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def alive(self) -> bool:
        return self.process.poll() is None

    def stop(self, timeout_s: float = 30.0) -> int:
        """SIGTERM (graceful: drains accepted requests), SIGKILL after ``timeout_s``; the exit code."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(10)
        return self.process.returncode

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S, require_ready: bool = True) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not self.alive():
                raise RuntimeError(f"the service exited with {self.process.returncode}:\n{self.log()[-4000:]}")
            try:
                response = httpx.get(f"{self.url}/v2/health/ready", timeout=2)
                if response.status_code == 200 or (not require_ready and response.status_code == 503):
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise TimeoutError(f"the service was not ready within {timeout_s:.0f} s:\n{self.log()[-4000:]}")


@pytest.fixture(scope="session")
def start_service(tmp_path_factory):
    started: list[LiveService] = []

    def start(
        repository: Path | None,
        *,
        wait_ready: bool = True,
        env: dict | None = None,
        grpc: bool = False,
        args: tuple[str, ...] = (),
        **settings,
    ) -> LiveService:
        port = free_port()
        workdir = tmp_path_factory.mktemp("service")
        # eager unless a test asks otherwise: the service's default (auto) compiles at warm-up, which
        # these random-weight repositories would pay for nothing; a setting passed as None is left out
        # (the service's own default applies), and so is repository=None (the bundled models/zoo)
        # no gRPC listener (its default port 8001 would collide) unless a test asks: grpc=True, a free port
        values = {
            "model_repository": None if repository is None else str(repository),
            "log_level": "info",
            "execution_path": "eager",
            "grpc_port": free_port() if grpc else 0,
            **settings,
        }
        values = {k: v for k, v in values.items() if v is not None}
        if "grid_shape" in values:
            values["grid_shape"] = list(values["grid_shape"])
        config = workdir / "settings.yaml"
        config.write_text(yaml.safe_dump(values))
        log_path = workdir / "server.log"
        extra_env = {str(k): str(v) for k, v in (env or {}).items()}
        env = {k: v for k, v in os.environ.items() if not k.startswith("GSSC_") or k == "GSSC_REAL_DATA"}
        # no viewer demo scenes unless a test asks (a fuzzer hitting /viewer/samples would generate them)
        env["GSSC_VIEWER_DEMO"] = "0"
        env.update(extra_env)
        env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        with open(log_path, "wb") as log:
            process = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "clients.cli",
                    "serve",
                    "--config",
                    str(config),
                    "--host",
                    "127.0.0.1",
                    "--port",
                    str(port),
                    *args,
                ],
                cwd=REPO_ROOT,
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        service = LiveService(
            f"http://127.0.0.1:{port}",
            port,
            None if repository is None else Path(repository),
            values,
            log_path,
            process,
        )
        started.append(service)
        service.wait_ready(require_ready=wait_ready)
        return service

    yield start
    for service in started:
        service.stop(timeout_s=10)


@pytest.fixture(scope="session")
def tiny_repository_full_grid(tmp_path_factory) -> Path:
    return build_tiny_repository(tmp_path_factory.mktemp("repo-full"), FULL_GRID, refiner_overrides=MINIMAL_REFINER)


@pytest.fixture(scope="session")
def tiny_repository_small_grid(tmp_path_factory) -> Path:
    return build_tiny_repository(tmp_path_factory.mktemp("repo-small"), SMALL_GRID)


@pytest.fixture(scope="session")
def live_service(start_service, tiny_repository_full_grid) -> LiveService:
    return start_service(tiny_repository_full_grid, warmup_runs=0, torch_threads=2)
