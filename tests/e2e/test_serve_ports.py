"""The ports of ``gssc serve``, tried as a new user would: the gRPC port is a setting of its own
(``--grpc-port``, ``GSSC_GRPC_PORT``) that ``--port`` does not move, and a port another server holds
(HTTP or gRPC) is one line naming the setting and exit code 2 (the documented usage error), not a
traceback."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest

from conftest import REPO_ROOT, free_port

pytestmark = pytest.mark.slow
tritonclient_grpc = pytest.importorskip("tritonclient.grpc", reason="tritonclient[grpc] is a test extra")


def grpc_live(port: int) -> bool:
    client = tritonclient_grpc.InferenceServerClient(url=f"127.0.0.1:{port}")
    try:
        return client.is_server_live()
    finally:
        client.close()


def test_grpc_follows_its_own_flag_not_the_http_port(start_service, tiny_repository_small_grid):
    grpc_port = free_port()
    service = start_service(
        tiny_repository_small_grid, grid_shape=(32, 32, 16), warmup_runs=0, args=("--grpc-port", str(grpc_port))
    )
    assert grpc_live(grpc_port)
    assert f"gRPC (inference.GRPCInferenceService, grpc.health.v1) on 127.0.0.1:{grpc_port}" in service.log()
    assert service.stop() == 0


def test_grpc_follows_the_environment(start_service, tiny_repository_small_grid):
    grpc_port = free_port()
    service = start_service(
        tiny_repository_small_grid, grid_shape=(32, 32, 16), warmup_runs=0, env={"GSSC_GRPC_PORT": str(grpc_port)}
    )
    assert grpc_live(grpc_port)
    assert service.stop() == 0


def serve(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    environment = {k: v for k, v in os.environ.items() if not k.startswith("GSSC_")}
    environment.update(env or {}, PYTHONPATH=str(REPO_ROOT) + os.pathsep + environment.get("PYTHONPATH", ""))
    return subprocess.run(
        [sys.executable, "-m", "clients.cli", "serve", "--host", "127.0.0.1", *args],
        cwd=REPO_ROOT,
        env=environment,
        capture_output=True,
        text=True,
        timeout=120,
    )


def problem_lines(stderr: str) -> list[str]:
    """stderr without log records (``%(asctime)s LEVEL name: message``)."""
    return [ln for ln in stderr.splitlines() if ln.strip() and not ln[:4].isdigit()]


@pytest.fixture
def taken_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:  # another server, listening
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        yield sock.getsockname()[1]


def test_an_http_port_in_use_is_one_line_and_exit_2(taken_port):
    done = serve("--port", str(taken_port), "--grpc-port", "0")
    assert done.returncode == 2, done.stderr
    lines = problem_lines(done.stderr)
    assert lines == [
        f"gssc serve: cannot listen for HTTP on 127.0.0.1:{taken_port}: Address already in use; choose another "
        "port: setting port (GSSC_PORT, gssc serve --port)"
    ], done.stderr
    assert "Traceback" not in done.stderr


def test_a_grpc_port_in_use_is_one_line_and_exit_2(taken_port):
    done = serve("--port", str(free_port()), env={"GSSC_GRPC_PORT": str(taken_port)})
    assert done.returncode == 2, done.stderr
    lines = problem_lines(done.stderr)
    assert len(lines) == 1 and lines[0].startswith(
        f"gssc serve: cannot listen for gRPC on 127.0.0.1:{taken_port}: Address already in use"
    ), done.stderr
    assert "setting grpc_port (GSSC_GRPC_PORT, gssc serve --grpc-port; 0: no gRPC)" in lines[0]
    assert "Traceback" not in done.stderr


def test_the_help_documents_the_grpc_default_and_that_port_does_not_move_it():
    done = subprocess.run(
        [sys.executable, "-m", "clients.cli", "serve", "--help"], cwd=REPO_ROOT, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    text = " ".join(done.stdout.split())
    assert "its own setting whatever --port says (default 8001, setting grpc_port, GSSC_GRPC_PORT); 0 = no gRPC" in text
