"""Triton's protocol extensions beside inference, in-process (FastAPI TestClient and the gRPC frontend
on a free port, a token set, a tiny random-weight repository at 32 x 32 x 16): the repository index,
per-model statistics, log settings, the extensions the server metadata lists, and what the service
does not offer. Shapes and field names are Triton's: the protobuf messages ``tritonclient[grpc]``
ships (``service_pb2``, ``model_config_pb2``) parse the HTTP answers strictly. Every bad request is a
4xx (gRPC: INVALID_ARGUMENT, NOT_FOUND, UNIMPLEMENTED), never a 5xx."""

from __future__ import annotations

import json
import logging
import time

import grpc
import numpy as np
import pytest
from fastapi.testclient import TestClient
from google.protobuf import json_format
from tritonclient.grpc import model_config_pb2 as mc
from tritonclient.grpc import service_pb2 as pb
from tritonclient.grpc import service_pb2_grpc as pb_grpc

from service.app import create_app
from service.log_settings import LOGGERS
from service.settings import ServiceSettings
from support_service import (
    BASE_NAME,
    REFINER_NAME,
    SMALL_GRID,
    build_tiny_repository,
    free_port,
    sparse_occupancy,
    wait_until_ready,
)

TOKEN = "extensions-secret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
GRPC_AUTH = (("authorization", f"Bearer {TOKEN}"),)
PACKED = SMALL_GRID[0] * SMALL_GRID[1] * SMALL_GRID[2] // 8
VOXELS = SMALL_GRID[0] * SMALL_GRID[1] * SMALL_GRID[2]
HEADER = "Inference-Header-Content-Length"
SETTINGS = {"max_batch_size": 2, "max_wait_ms": 50.0, "queue_size": 6, "request_deadline_s": 40.0}


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    repository = build_tiny_repository(tmp_path_factory.mktemp("repo"), SMALL_GRID)
    settings = ServiceSettings(
        model_repository=repository, grid_shape=SMALL_GRID, grpc_port=free_port(), api_token=TOKEN, **SETTINGS
    )
    levels = {name: logging.getLogger(name).level for name in LOGGERS}
    app = create_app(settings)
    try:
        with TestClient(app, base_url="http://localhost", headers=AUTH, raise_server_exceptions=False) as c:
            wait_until_ready(c)
            yield c
    finally:  # the log settings change the process's logging: put it back
        for name, level in levels.items():
            logging.getLogger(name).setLevel(level)


@pytest.fixture(scope="module")
def stub(client):
    port = client.app.state.service.settings.grpc_port
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        yield pb_grpc.GRPCInferenceServiceStub(channel)


def infer(client, frames: int = 1, **body) -> object:
    """One OIP JSON inference of ``frames`` sweeps (steps 1 unless ``parameters`` say otherwise)."""
    packed = np.stack([np.packbits(sparse_occupancy(SMALL_GRID, seed=s)) for s in range(frames)])
    request = {
        "inputs": [{"name": "occupancy", "datatype": "UINT8", "shape": [frames, PACKED], "data": packed.tolist()}],
        "parameters": {"steps": 1},
        **body,
    }
    return client.post(f"/v2/models/{REFINER_NAME}/infer", json=request)


def error_of(response, status: int) -> str:
    assert response.status_code == status, (response.status_code, response.text[:500])
    return response.json()["error"]


def rpc_error(call, request, metadata=GRPC_AUTH) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as refused:
        call(request, metadata=metadata, timeout=30)
    return refused.value


# ---------------------------------------------------------------------------------------------
# The extensions listed are the ones that answer


def _answers(response) -> bool:
    assert response.status_code < 500, (response.status_code, response.text[:300])
    return response.status_code == 200


def test_server_metadata_lists_exactly_the_extensions_that_answer(client, stub):
    packed = np.packbits(sparse_occupancy(SMALL_GRID, seed=1)).tobytes()
    header = (
        b'{"inputs":[{"name":"occupancy","datatype":"UINT8","shape":[1,%d],"parameters":{"binary_data_size":%d}}],'
        b'"outputs":[{"name":"labels","parameters":{"binary_data":true}}],"parameters":{"steps":0}}'
    ) % (PACKED, PACKED)
    binary = client.post(
        f"/v2/models/{REFINER_NAME}/infer",
        content=header + packed,
        headers={HEADER: str(len(header)), "Content-Type": "application/octet-stream"},
    )
    head = json.loads(binary.content[: int(binary.headers[HEADER])]) if binary.status_code == 200 else {}
    model = f"/v2/models/{REFINER_NAME}"
    probes = {  # each extension's own endpoint or request field, as Triton's extension documents define them
        "binary_tensor_data": _answers(binary) and head["outputs"][0]["parameters"]["binary_data_size"] == VOXELS,
        "parameters": _answers(binary) and head.get("parameters", {}).get("steps") == 0,
        "model_repository": _answers(client.post("/v2/repository/index")),
        "model_configuration": _answers(client.get(f"{model}/config")),
        "statistics": _answers(client.get("/v2/models/stats")),
        "logging": _answers(client.get("/v2/logging")),
        "trace": _answers(client.get("/v2/trace/setting")),
        "system_shared_memory": _answers(client.get("/v2/systemsharedmemory/status")),
        "cuda_shared_memory": _answers(client.get("/v2/cudasharedmemory/status")),
        "classification": _answers(infer(client, outputs=[{"name": "labels", "parameters": {"classification": 2}}])),
        "schedule_policy": _answers(infer(client, parameters={"steps": 0, "priority": 1, "timeout": 10_000})),
        "sequence": _answers(infer(client, parameters={"steps": 0, "sequence_id": 7, "sequence_start": True})),
    }
    served = sorted(name for name, answered in probes.items() if answered)
    listed = client.get("/v2").json()["extensions"]
    assert sorted(listed) == served and len(set(listed)) == len(listed), probes
    assert list(stub.ServerMetadata(pb.ServerMetadataRequest(), metadata=GRPC_AUTH).extensions) == listed


# ---------------------------------------------------------------------------------------------
# Repository index


def test_the_repository_index_lists_every_model_with_its_state(client, stub):
    index = client.post("/v2/repository/index").json()
    # a JSON array of Triton's ModelIndex (strict: an unknown field would fail)
    parsed = [json_format.ParseDict(entry, pb.RepositoryIndexResponse.ModelIndex()) for entry in index]
    by_name = {m.name: m for m in parsed}
    assert sorted(by_name) == sorted([BASE_NAME, REFINER_NAME])
    assert by_name[REFINER_NAME].state == "READY" and by_name[REFINER_NAME].version == "1"
    assert not by_name[REFINER_NAME].reason
    assert by_name[BASE_NAME].state == "UNAVAILABLE" and "base" in by_name[BASE_NAME].reason
    ready = client.post("/v2/repository/index", json={"ready": True}).json()
    assert [m["name"] for m in ready] == [REFINER_NAME]
    over_grpc = stub.RepositoryIndex(pb.RepositoryIndexRequest(), metadata=GRPC_AUTH)
    assert [json_format.MessageToDict(m) for m in over_grpc.models] == index
    only_ready = stub.RepositoryIndex(pb.RepositoryIndexRequest(ready=True), metadata=GRPC_AUTH)
    assert [m.name for m in only_ready.models] == [REFINER_NAME]


@pytest.mark.parametrize(
    "body, field",
    [({"ready": "yes"}, "ready"), ({"readdy": True}, "readdy"), ({"repository_name": "other"}, "repository_name")],
)
def test_a_bad_repository_index_request_is_400_naming_the_field(client, body, field):
    assert field in error_of(client.post("/v2/repository/index", json=body), 400)


def test_the_repository_index_needs_the_token(client, stub):
    assert client.post("/v2/repository/index", headers={"Authorization": ""}).status_code == 401
    refused = rpc_error(stub.RepositoryIndex, pb.RepositoryIndexRequest(), metadata=())
    assert refused.code() == grpc.StatusCode.UNAUTHENTICATED


# ---------------------------------------------------------------------------------------------
# Statistics


def stats_of(client, name: str = REFINER_NAME) -> dict:
    response = client.get(f"/v2/models/{name}/stats")
    assert response.status_code == 200, response.text
    (stats,) = response.json()["model_stats"]
    json_format.ParseDict(stats, pb.ModelStatistics())  # Triton's message, field for field
    return stats


def _counts(stats: dict) -> dict:
    return {k: v["count"] for k, v in stats["inference_stats"].items()}


def test_one_inference_counts_one_request_one_execution_and_its_times(client):
    before = stats_of(client)
    started_ms = time.time() * 1000
    assert infer(client).status_code == 200
    after = stats_of(client)
    assert after["name"] == REFINER_NAME and after["version"] == "1"
    assert after["inference_count"] == before["inference_count"] + 1
    assert after["execution_count"] == before["execution_count"] + 1
    grown = {k: _counts(after)[k] - _counts(before)[k] for k in _counts(after)}
    assert grown == {
        "success": 1,
        "fail": 0,
        "queue": 1,
        "compute_input": 1,
        "compute_infer": 1,
        "compute_output": 1,
        "cache_hit": 0,
        "cache_miss": 0,
    }
    for stage in ("success", "compute_input", "compute_infer", "compute_output"):  # a real run takes time
        assert after["inference_stats"][stage]["ns"] > before["inference_stats"][stage]["ns"], stage
    stages = after["inference_stats"]
    spent = {k: stages[k]["ns"] - before["inference_stats"][k]["ns"] for k in stages}
    # the request's stages lie within its whole time
    assert spent["queue"] + spent["compute_infer"] + spent["compute_input"] <= spent["success"]
    assert started_ms - 1 <= after["last_inference"] <= time.time() * 1000 + 1


def test_a_request_of_two_frames_is_two_inferences_in_one_batch_of_two(client):
    before = stats_of(client)
    assert infer(client, frames=2).status_code == 200
    after = stats_of(client)
    assert after["inference_count"] == before["inference_count"] + 2  # Triton: each frame of a batch counts
    assert _counts(after)["success"] == _counts(before)["success"] + 1  # one request
    assert after["execution_count"] == before["execution_count"] + 1  # max_batch_size 2: one pipeline batch

    def pairs(stats):
        return {b["batch_size"]: b["compute_infer"]["count"] for b in stats["batch_stats"]}

    assert pairs(after).get(2, 0) == pairs(before).get(2, 0) + 1
    two = next(b for b in after["batch_stats"] if b["batch_size"] == 2)
    assert two["compute_infer"]["ns"] > 0


def test_a_failed_request_counts_as_a_failure(client):
    before = stats_of(client)
    # confidence needs a refiner step: refused after the model was resolved
    assert infer(client, parameters={"steps": 0}, outputs=[{"name": "confidence"}]).status_code == 422
    after = stats_of(client)
    assert _counts(after)["fail"] == _counts(before)["fail"] + 1
    assert after["inference_stats"]["fail"]["ns"] > before["inference_stats"]["fail"]["ns"]
    assert _counts(after)["success"] == _counts(before)["success"]
    assert after["inference_count"] == before["inference_count"]


def test_statistics_of_every_model_and_over_grpc_agree(client, stub):
    listing = client.get("/v2/models/stats").json()["model_stats"]
    assert [s["name"] for s in listing] == [REFINER_NAME]
    versioned = client.get(f"/v2/models/{REFINER_NAME}/versions/1/stats").json()["model_stats"]
    over_grpc = stub.ModelStatistics(pb.ModelStatisticsRequest(name=REFINER_NAME), metadata=GRPC_AUTH)
    as_http = json_format.MessageToDict(
        over_grpc, preserving_proto_field_name=True, always_print_fields_with_no_presence=True
    )
    assert json_format.ParseDict({"model_stats": versioned}, pb.ModelStatisticsResponse()) == over_grpc, as_http
    everything = stub.ModelStatistics(pb.ModelStatisticsRequest(), metadata=GRPC_AUTH)
    assert [s.name for s in everything.model_stats] == [REFINER_NAME]


@pytest.mark.parametrize(
    "path, words",
    [
        ("/v2/models/no-such-model/stats", "unknown model 'no-such-model'"),
        (f"/v2/models/{BASE_NAME}/stats", "is a base"),
        (f"/v2/models/{REFINER_NAME}/versions/7/stats", "no version '7'"),
    ],
)
def test_statistics_of_an_unknown_model_is_400_as_triton_answers(client, path, words):
    assert words in error_of(client.get(path), 400)


def test_statistics_of_an_unknown_model_over_grpc_is_not_found(stub):
    refused = rpc_error(stub.ModelStatistics, pb.ModelStatisticsRequest(name="no-such-model"))
    assert refused.code() == grpc.StatusCode.NOT_FOUND and "unknown model" in refused.details()


# ---------------------------------------------------------------------------------------------
# Log settings

TRITON_LOG_SETTINGS = {"log_file", "log_info", "log_warning", "log_error", "log_verbose_level", "log_format"}


def test_log_settings_read_and_change_the_python_logging_level(client, stub):
    current = client.get("/v2/logging").json()
    assert TRITON_LOG_SETTINGS <= set(current)
    service_logger = logging.getLogger("service.dataplane")

    verbose = client.post("/v2/logging", json={"log_verbose_level": 1})
    assert verbose.status_code == 200, verbose.text
    assert verbose.json()["log_verbose_level"] == 1 and verbose.json()["log_level"] == "debug"
    assert service_logger.isEnabledFor(logging.DEBUG)
    assert logging.getLogger("uvicorn.access").getEffectiveLevel() == logging.DEBUG

    quiet = client.post("/v2/logging", json={"log_verbose_level": 0, "log_info": False}).json()
    assert quiet["log_info"] is False and quiet["log_warning"] is True and quiet["log_level"] == "warning"
    assert not service_logger.isEnabledFor(logging.INFO) and service_logger.isEnabledFor(logging.WARNING)
    assert client.get("/v2/logging").json() == quiet

    # gRPC: tritonclient.grpc sends log_verbose_level as uint32_param, the switches as bool_param
    request = pb.LogSettingsRequest()
    request.settings["log_info"].bool_param = True
    answer = stub.LogSettings(request, metadata=GRPC_AUTH)
    assert answer.settings["log_info"].bool_param is True and answer.settings["log_level"].string_param == "info"
    assert service_logger.isEnabledFor(logging.INFO) and not service_logger.isEnabledFor(logging.DEBUG)
    read = stub.LogSettings(pb.LogSettingsRequest(), metadata=GRPC_AUTH)
    assert {k: json_format.MessageToDict(v) for k, v in read.settings.items()}.keys() >= TRITON_LOG_SETTINGS
    assert read.settings["log_verbose_level"].uint32_param == 0

    by_name = client.post("/v2/logging", json={"log_level": "error"}).json()
    assert (by_name["log_info"], by_name["log_warning"], by_name["log_error"]) == (False, False, True)
    # a switch turned on turns the more severe ones on too (the level is a threshold): from error to debug
    louder = client.post("/v2/logging", json={"log_verbose_level": 3}).json()
    assert (louder["log_verbose_level"], louder["log_info"], louder["log_warning"]) == (3, True, True)
    assert louder["log_level"] == "debug" and service_logger.isEnabledFor(logging.DEBUG)
    # and one turned off turns the less severe ones off: from debug, warnings off leaves errors only
    quieter = client.post("/v2/logging", json={"log_warning": False}).json()
    assert (quieter["log_verbose_level"], quieter["log_info"], quieter["log_error"]) == (0, False, True)
    assert not service_logger.isEnabledFor(logging.WARNING) and service_logger.isEnabledFor(logging.ERROR)
    client.post("/v2/logging", json={"log_level": "info"})


@pytest.mark.parametrize(
    "body, words",
    [
        ({"log_info": "yes"}, "log_info must be true or false"),
        ({"log_verbose_level": -1}, "log_verbose_level must be an integer"),
        ({"log_verbose_level": True}, "log_verbose_level must be an integer"),
        ({"log_level": "loud"}, "log_level must be one of"),
        ({"log_level": "debug", "log_info": True}, "not both"),
        ({"log_warning": False, "log_info": True}, "log_warning off with log_info on"),
        ({"log_error": False, "log_verbose_level": 2}, "log_error off with log_verbose_level on"),
        ({"log_file": "/tmp/server.log"}, "log_file"),
        ({"log_format": "ISO8601"}, "log_format"),
        ({"log_colour": True}, "unknown log settings ['log_colour']"),
    ],
)
def test_a_bad_log_setting_is_400_naming_it_and_changes_nothing(client, body, words):
    before = client.get("/v2/logging").json()
    assert words in error_of(client.post("/v2/logging", json=body), 400)
    assert client.get("/v2/logging").json() == before


def test_a_bad_log_setting_over_grpc_is_invalid_argument(stub):
    request = pb.LogSettingsRequest()
    request.settings["log_info"].string_param = "yes"
    refused = rpc_error(stub.LogSettings, request)
    assert refused.code() == grpc.StatusCode.INVALID_ARGUMENT and "log_info" in refused.details()


def test_the_log_settings_need_the_token(client, stub):
    for response in (
        client.get("/v2/logging", headers={"Authorization": ""}),
        client.post("/v2/logging", json={"log_level": "debug"}, headers={"Authorization": "Bearer wrong"}),
    ):
        assert response.status_code == 401
    request = pb.LogSettingsRequest()
    request.settings["log_verbose_level"].uint32_param = 1
    assert rpc_error(stub.LogSettings, request, metadata=()).code() == grpc.StatusCode.UNAUTHENTICATED
    assert client.get("/v2/logging").json()["log_verbose_level"] == 0


def test_a_log_settings_body_a_browser_posts_from_any_page_is_refused(client):
    response = client.post("/v2/logging", content=b'{"log_level": "debug"}', headers={"Content-Type": "text/plain"})
    assert response.status_code == 415


# ---------------------------------------------------------------------------------------------
# Not offered: a sentence naming it, a 4xx / UNIMPLEMENTED, never "Method not implemented!"


@pytest.mark.parametrize(
    "method, path, words",
    [
        ("GET", "/v2/trace/setting", "trace settings"),
        ("POST", f"/v2/models/{REFINER_NAME}/trace/setting", "trace settings"),
        ("GET", "/v2/systemsharedmemory/status", "system shared memory"),
        ("POST", "/v2/systemsharedmemory/region/r/register", "system shared memory"),
        ("GET", "/v2/cudasharedmemory/status", "CUDA shared memory"),
        ("POST", f"/v2/repository/models/{REFINER_NAME}/load", "loading and unloading models"),
        ("POST", f"/v2/repository/models/{REFINER_NAME}/unload", "loading and unloading models"),
    ],
)
def test_what_is_not_offered_over_http_says_so(client, method, path, words):
    message = error_of(client.request(method, path, json={}), 404)
    assert words in message and "not offered by gssc-serve" in message


NOT_OFFERED_RPCS = {
    "TraceSetting": (pb.TraceSettingRequest(), "trace settings"),
    "SystemSharedMemoryStatus": (pb.SystemSharedMemoryStatusRequest(), "system shared memory"),
    "SystemSharedMemoryRegister": (pb.SystemSharedMemoryRegisterRequest(), "system shared memory"),
    "SystemSharedMemoryUnregister": (pb.SystemSharedMemoryUnregisterRequest(), "system shared memory"),
    "CudaSharedMemoryStatus": (pb.CudaSharedMemoryStatusRequest(), "CUDA shared memory"),
    "CudaSharedMemoryRegister": (pb.CudaSharedMemoryRegisterRequest(), "CUDA shared memory"),
    "CudaSharedMemoryUnregister": (pb.CudaSharedMemoryUnregisterRequest(), "CUDA shared memory"),
    "RepositoryModelLoad": (pb.RepositoryModelLoadRequest(), "loading and unloading models"),
    "RepositoryModelUnload": (pb.RepositoryModelUnloadRequest(), "loading and unloading models"),
}


def test_every_rpc_of_the_protocol_answers_or_says_it_is_not_offered(stub, caplog):
    methods = [m.name for m in pb.DESCRIPTOR.services_by_name["GRPCInferenceService"].methods]
    offered = {"ServerLive", "ServerReady", "ModelReady", "ServerMetadata", "ModelMetadata", "ModelConfig"}
    offered |= {"ModelInfer", "ModelStreamInfer", "ModelStatistics", "RepositoryIndex", "LogSettings"}
    assert set(methods) == offered | set(NOT_OFFERED_RPCS)  # the protocol has no RPC this test forgets
    for method, (request, words) in NOT_OFFERED_RPCS.items():
        refused = rpc_error(getattr(stub, method), request)
        assert refused.code() == grpc.StatusCode.UNIMPLEMENTED, method
        details = refused.details()
        assert details.startswith(f"inference.GRPCInferenceService/{method}: "), details
        assert "not offered by gssc-serve" in details, details
        assert words in details and "Method not implemented" not in details, details
    for method in ("ModelStatistics", "RepositoryIndex", "LogSettings"):
        request = getattr(pb, f"{method}Request")()
        assert getattr(stub, method)(request, metadata=GRPC_AUTH) is not None
    assert "Traceback" not in caplog.text and "NotImplementedError" not in caplog.text


# ---------------------------------------------------------------------------------------------
# The model configuration means what Triton's does


def test_the_model_configuration_uses_tritons_fields_for_the_batcher(client, stub):
    config = client.get(f"/v2/models/{REFINER_NAME}/config").json()
    message = json_format.ParseDict(config, mc.ModelConfig())  # strict: every field is Triton's
    assert message.backend == "python" and not message.platform
    assert message.max_batch_size == SETTINGS["max_batch_size"]  # the largest batch the batcher forms
    batching = message.dynamic_batching
    assert batching.max_queue_delay_microseconds == 50_000
    assert batching.default_queue_policy.max_queue_size == SETTINGS["queue_size"]
    assert batching.default_queue_policy.default_timeout_microseconds == 40_000_000
    assert batching.default_queue_policy.timeout_action == mc.ModelQueuePolicy.REJECT
    over_grpc = stub.ModelConfig(pb.ModelConfigRequest(name=REFINER_NAME), metadata=GRPC_AUTH).config
    assert over_grpc == message
    assert client.get(f"/v2/models/{REFINER_NAME}").json()["platform"] == "python"
