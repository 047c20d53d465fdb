"""`GET /v2/models/{name}/config`: the official Triton client's `get_model_config` over HTTP against a
real uvicorn reads a Triton model configuration whose batching follows the service's settings in
Triton's own fields and whose tensors are the served grid's, and it is the configuration the gRPC
`ModelConfig` answers."""

from __future__ import annotations

import pytest
from google.protobuf import json_format
from tritonclient.grpc import model_config_pb2 as mc

from support_service import REFINER_NAME, SMALL_GRID

SETTINGS = {"max_batch_size": 4, "max_wait_ms": 7.5, "queue_size": 9}


@pytest.fixture(scope="module")
def service(start_service, tiny_repository_small_grid):
    return start_service(tiny_repository_small_grid, grpc=True, grid_shape=SMALL_GRID, warmup_runs=0, **SETTINGS)


def test_tritonclient_http_reads_the_model_configuration(service):
    import tritonclient.http as triton

    client = triton.InferenceServerClient(url=f"127.0.0.1:{service.port}")
    try:
        config = client.get_model_config(REFINER_NAME)
        versioned = client.get_model_config(REFINER_NAME, model_version="1")
        with pytest.raises(triton.InferenceServerException, match="known models"):
            client.get_model_config("no-such-model")
        with pytest.raises(triton.InferenceServerException, match="no version"):
            client.get_model_config(REFINER_NAME, model_version="7")
    finally:
        client.close()
    assert versioned == config
    # Triton's ModelConfig, field for field (ParseDict refuses a field the message does not have)
    json_format.ParseDict(config, mc.ModelConfig())
    # PyTorch modules run from Python: Triton's python backend (as the exported Triton repository says)
    assert config["name"] == REFINER_NAME and config["backend"] == "python" and "platform" not in config
    # the settings above: batches of up to 4 formed within 7.5 ms, 9 frames queued at most, requests
    # refused once the 300 s default request deadline passes (the queue policy's default action, REJECT)
    assert config["max_batch_size"] == 4
    assert config["dynamic_batching"] == {
        "max_queue_delay_microseconds": 7500,
        "default_queue_policy": {"default_timeout_microseconds": 300_000_000, "max_queue_size": 9},
    }
    inputs = {t["name"]: t for t in config["input"]}
    outputs = {t["name"]: t for t in config["output"]}
    # 32 x 32 x 16 voxels: 2048 packed bytes per sweep; dims exclude the batch axis
    assert inputs["occupancy"] == {"name": "occupancy", "data_type": "TYPE_UINT8", "dims": [2048], "optional": True}
    assert inputs["base_labels"] == {
        "name": "base_labels",
        "data_type": "TYPE_UINT8",
        "dims": [32, 32, 16],
        "optional": True,
    }
    assert inputs["scan"]["data_type"] == "TYPE_FP32" and inputs["scan"]["optional"]
    assert outputs["labels"] == {"name": "labels", "data_type": "TYPE_UINT8", "dims": [32, 32, 16]}
    assert outputs["bev"] == {"name": "bev", "data_type": "TYPE_UINT8", "dims": [32, 32]}
    assert outputs["confidence"]["data_type"] == "TYPE_FP32"


def test_http_and_grpc_answer_the_same_configuration(service):
    import tritonclient.grpc as triton_grpc
    import tritonclient.http as triton

    http = triton.InferenceServerClient(url=f"127.0.0.1:{service.port}")
    grpc = triton_grpc.InferenceServerClient(url=f"127.0.0.1:{service.settings['grpc_port']}")
    try:
        over_http = http.get_model_config(REFINER_NAME)
        over_grpc = grpc.get_model_config(REFINER_NAME, as_json=True)["config"]
    finally:
        http.close()
        grpc.close()
    # proto3 JSON quotes 64-bit integers; Triton's HTTP JSON (and ours) writes numbers
    unquote = {"dims", "max_queue_delay_microseconds", "default_timeout_microseconds"}

    def numbers(value, key=""):
        if isinstance(value, dict):
            return {k: numbers(v, k) for k, v in value.items()}
        if isinstance(value, list):
            return [numbers(v, key) for v in value]
        return int(value) if key in unquote else value

    assert over_http == numbers(over_grpc)
