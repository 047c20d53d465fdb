"""Real server processes for the e2e tests and the deploy scripts: ``gssc serve``
(:func:`launch_service`, what the ``start_service`` fixture of tests/e2e/conftest.py starts) and the
real Triton Inference Server on a ``gssc export triton --pipeline`` repository (:func:`start_triton`,
:func:`export_pipeline`), each a :class:`LiveService` on free loopback ports.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import yaml

from support_service import BASE_NAME, REFINER_NAME, free_port

REPO_ROOT = Path(__file__).resolve().parents[1]
READY_TIMEOUT_S = float(
    os.environ.get("GSSC_TEST_READY_TIMEOUT_S", "600")
)  # a cold compile of the default path took > 240 s on a loaded machine
TRITON_READY_TIMEOUT_S = 300.0


@dataclass
class LiveService:
    url: str
    port: int
    repository: Path | None
    settings: dict
    log_path: Path
    process: subprocess.Popen = field(repr=False)
    shared: bool = False  # kept until session end (``live_service``), not stopped with its module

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


def launch_service(
    repository: Path | None,
    workdir: Path,
    *,
    env: dict | None = None,
    grpc: bool = False,
    args: tuple[str, ...] = (),
    **settings,
) -> LiveService:
    """Start ``python -m clients.cli serve`` on a free loopback port with ``settings`` (names of
    ``service.settings.ServiceSettings``) written to ``workdir/settings.yaml``; its log is
    ``workdir/server.log``. Returns at once: call :meth:`LiveService.wait_ready`."""
    port = free_port()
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
    command = [sys.executable, "-m", "clients.cli", "serve", "--config", str(config)]
    command += ["--host", "127.0.0.1", "--port", str(port), *args]
    with open(log_path, "wb") as log:
        process = subprocess.Popen(command, cwd=REPO_ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    return LiveService(
        f"http://127.0.0.1:{port}",
        port,
        None if repository is None else Path(repository),
        values,
        log_path,
        process,
    )


def export_pipeline(out: Path, repository: Path, name: str = REFINER_NAME) -> None:
    """``gssc export triton --pipeline`` of ``repository``'s refiner and base into ``out`` as ``name``."""
    from clients.cli import main

    args = ["export", "triton", "--pipeline", "--out", str(out), "--name", name]
    args += ["--model", str(repository / REFINER_NAME), "--base", str(repository / BASE_NAME)]
    if main(args) != 0:
        raise RuntimeError(f"gssc export triton --pipeline of {repository} failed")


def start_triton(
    model_repository: Path, workdir: Path, *, threads: int = 2, ready_timeout_s: float = TRITON_READY_TIMEOUT_S
) -> LiveService:
    """``tritonserver`` on ``model_repository``, on free loopback ports (``settings["grpc_port"]``),
    ``threads`` torch threads in its Python backend; stopped by its process (:meth:`LiveService.stop`:
    SIGTERM, then SIGKILL)."""
    from service import triton_launch

    http_port, grpc_port, metrics_port = free_port(), free_port(), free_port()
    env = triton_launch.environment()
    env["OMP_NUM_THREADS"] = str(threads)
    log_path = workdir / "tritonserver.log"
    backends = triton_launch.backend_directory(workdir)
    command = triton_launch.command(
        model_repository, backends, http_port=http_port, grpc_port=grpc_port, metrics_port=metrics_port
    )
    with open(log_path, "wb") as log:
        process = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT)
    server = LiveService(
        f"http://127.0.0.1:{http_port}", http_port, model_repository, {"grpc_port": grpc_port}, log_path, process
    )
    try:
        server.wait_ready(ready_timeout_s)
    except BaseException:
        server.stop()
        raise
    return server
