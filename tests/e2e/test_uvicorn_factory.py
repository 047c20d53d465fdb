"""``uvicorn --factory service.app:create_app``, the way a FastAPI user runs an app, is the service
``gssc serve`` runs: with ``GSSC_GRPC_PORT`` set, the app's own lifespan serves the KServe v2 / Triton
gRPC protocol beside HTTP (the official ``tritonclient.grpc`` gets the labels ``/v1/complete`` gives),
the application's log lines appear, and SIGTERM drains and stops both."""

from __future__ import annotations

import os
import subprocess
import sys

import httpx
import numpy as np
import pytest
import yaml

from conftest import REPO_ROOT, LiveService, free_port
from support_service import OCTET_STREAM, REFINER_NAME, SMALL_GRID, sparse_occupancy

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def factory_server(tiny_repository_small_grid, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("factory")
    config = workdir / "settings.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "model_repository": str(tiny_repository_small_grid),
                "grid_shape": list(SMALL_GRID),
                "execution_path": "eager",
                "warmup_runs": 0,
            }
        )
    )
    port, grpc_port = free_port(), free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("GSSC_")}
    env.update(
        GSSC_CONFIG_FILE=str(config),
        GSSC_GRPC_PORT=str(grpc_port),
        GSSC_VIEWER_DEMO="0",
        PYTHONPATH=str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", ""),
    )
    log_path = workdir / "uvicorn.log"
    command = [sys.executable, "-m", "uvicorn", "--factory", "service.app:create_app", "--host", "127.0.0.1"]
    with open(log_path, "wb") as log:
        process = subprocess.Popen(
            [*command, "--port", str(port)], cwd=REPO_ROOT, env=env, stdout=log, stderr=subprocess.STDOUT
        )
    server = LiveService(f"http://127.0.0.1:{port}", port, tiny_repository_small_grid, {}, log_path, process)
    try:
        server.wait_ready()
        yield server, grpc_port
    finally:
        server.stop()


def test_uvicorn_factory_with_grpc_port_answers_tritonclient_grpc(factory_server):
    import tritonclient.grpc as triton

    server, grpc_port = factory_server
    url, log_path = server.url, server.log_path
    occupancy = sparse_occupancy(SMALL_GRID, seed=5)
    packed = np.packbits(occupancy.reshape(-1))
    rest = httpx.post(
        f"{url}/v1/complete", content=packed.tobytes(), params={"steps": 1}, headers=OCTET_STREAM, timeout=120
    )
    assert rest.status_code == 200, rest.text
    client = triton.InferenceServerClient(url=f"127.0.0.1:{grpc_port}")
    try:
        assert client.is_server_live() and client.is_server_ready() and client.is_model_ready(REFINER_NAME)
        tensor = triton.InferInput("occupancy", [1, packed.size], "UINT8")
        tensor.set_data_from_numpy(packed[None])
        result = client.infer(
            REFINER_NAME, [tensor], outputs=[triton.InferRequestedOutput("labels")], parameters={"steps": 1}
        )
    finally:
        client.close()
    labels = result.as_numpy("labels")
    assert labels.shape == (1, *SMALL_GRID) and (labels > 0).any()
    np.testing.assert_array_equal(labels[0], np.frombuffer(rest.content, np.uint8).reshape(SMALL_GRID))

    log = log_path.read_text()
    # the application's own log lines, not only uvicorn's
    assert "service.app: ready: refiners" in log, log
    assert f"service.grpc_server: gRPC (inference.GRPCInferenceService, grpc.health.v1) on 127.0.0.1:{grpc_port}" in log

    server.stop(timeout_s=60)  # SIGTERM: uvicorn's own shutdown runs the app's (drain, then stop gRPC)
    assert "service.app: shut down" in log_path.read_text()
    assert "Traceback" not in log_path.read_text()
