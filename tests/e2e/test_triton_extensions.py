"""What Triton's users call first, against a REAL ``gssc serve`` process (32 x 32 x 16 grid, tiny
random-weight models, a token, gRPC on), through the UNCHANGED ``tritonclient.http`` and
``tritonclient.grpc``: the server metadata's extensions, the repository index, the statistics of one
real inference (counts of 1, times above 0), and the log settings (a record at the new level appears
in the server's log, one below it does not)."""

from __future__ import annotations

import time
import uuid

import httpx
import numpy as np
import pytest

from support_service import BASE_NAME, REFINER_NAME, SMALL_GRID, sparse_occupancy

pytestmark = pytest.mark.slow
triton_http = pytest.importorskip("tritonclient.http", reason="tritonclient[http] is a test extra")
triton_grpc = pytest.importorskip("tritonclient.grpc", reason="tritonclient[grpc] is a test extra")

TOKEN = "extensions-e2e-secret"


def http_auth() -> dict[str, str]:
    """The token header, a new dict each call: ``tritonclient.http`` adds its own headers to the dict it is
    given (``infer`` puts ``Inference-Header-Content-Length``, an int, there)."""
    return {"Authorization": f"Bearer {TOKEN}"}


GRPC_AUTH = {"authorization": f"Bearer {TOKEN}"}
LOG_WAIT_S = 15.0


@pytest.fixture(scope="module")
def service(start_service, tiny_repository_small_grid):
    return start_service(
        tiny_repository_small_grid, grid_shape=SMALL_GRID, warmup_runs=0, torch_threads=1, api_token=TOKEN, grpc=True
    )


@pytest.fixture(scope="module")
def http(service):
    client = triton_http.InferenceServerClient(url=f"127.0.0.1:{service.port}", network_timeout=120)
    yield client
    client.close()


@pytest.fixture(scope="module")
def grpc(service):
    client = triton_grpc.InferenceServerClient(url=f"127.0.0.1:{service.settings['grpc_port']}")
    yield client
    client.close()


def infer_once(http) -> None:
    packed = np.packbits(sparse_occupancy(SMALL_GRID, seed=5))[None]
    tensor = triton_http.InferInput("occupancy", list(packed.shape), "UINT8")
    tensor.set_data_from_numpy(packed, binary_data=True)
    result = http.infer(
        REFINER_NAME,
        [tensor],
        outputs=[triton_http.InferRequestedOutput("labels", binary_data=True)],
        parameters={"steps": 1},
        headers=http_auth(),
    )
    assert result.as_numpy("labels").shape == (1, *SMALL_GRID)


def test_the_statistics_of_one_inference_count_one(http, grpc):
    (fresh,) = http.get_inference_statistics(REFINER_NAME, headers=http_auth())["model_stats"]
    assert fresh["inference_count"] == 0, "this test needs a service no other test has inferred on"
    started_ms = time.time() * 1000
    infer_once(http)
    (stats,) = http.get_inference_statistics(REFINER_NAME, headers=http_auth())["model_stats"]
    assert stats["name"] == REFINER_NAME and stats["version"] == "1"
    assert stats["inference_count"] == 1 and stats["execution_count"] == 1
    assert started_ms - 1 <= stats["last_inference"] <= time.time() * 1000 + 1
    inference = stats["inference_stats"]
    for stage in ("success", "queue", "compute_input", "compute_infer", "compute_output"):
        assert inference[stage]["count"] == 1, (stage, inference)
    for stage in ("success", "compute_input", "compute_infer", "compute_output"):
        assert inference[stage]["ns"] > 0, (stage, inference)
    assert inference["fail"] == {"count": 0, "ns": 0}
    assert [(b["batch_size"], b["compute_infer"]["count"]) for b in stats["batch_stats"]] == [(1, 1)]
    # gRPC: the same figures (proto3 JSON writes 64-bit integers as strings)
    over_grpc = grpc.get_inference_statistics(REFINER_NAME, headers=GRPC_AUTH, as_json=True)["model_stats"][0]
    assert int(over_grpc["inference_count"]) == 1 and int(over_grpc["execution_count"]) == 1
    assert int(over_grpc["inference_stats"]["compute_infer"]["ns"]) == inference["compute_infer"]["ns"]
    # every model, and an unknown one: the 400 Triton's statistics extension answers
    everything = http.get_inference_statistics(headers=http_auth())["model_stats"]
    assert [s["name"] for s in everything] == [REFINER_NAME]
    with pytest.raises(triton_http.InferenceServerException) as unknown:
        http.get_inference_statistics("no-such-model", headers=http_auth())
    assert unknown.value.status() == "400" and "unknown model" in unknown.value.message()
    with pytest.raises(triton_grpc.InferenceServerException) as not_found:
        grpc.get_inference_statistics("no-such-model", headers=GRPC_AUTH)
    assert "NOT_FOUND" in str(not_found.value.status())


def test_the_server_metadata_and_repository_index(http, grpc):
    extensions = http.get_server_metadata(headers=http_auth())["extensions"]
    assert grpc.get_server_metadata(headers=GRPC_AUTH, as_json=True)["extensions"] == extensions
    for served in ("model_repository", "model_configuration", "statistics", "logging", "binary_tensor_data"):
        assert served in extensions
    for not_served in ("trace", "system_shared_memory", "cuda_shared_memory", "classification"):
        assert not_served not in extensions
    index = http.get_model_repository_index(headers=http_auth())
    assert {m["name"]: m["state"] for m in index} == {REFINER_NAME: "READY", BASE_NAME: "UNAVAILABLE"}
    assert all(m["version"] == "1" for m in index)
    assert grpc.get_model_repository_index(headers=GRPC_AUTH, as_json=True)["models"] == index
    with pytest.raises(triton_http.InferenceServerException) as unauthorized:
        http.get_model_repository_index()
    assert unauthorized.value.status() == "401"


def _logged(service, marker: str, timeout_s: float = LOG_WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if marker in service.log():
            return True
        time.sleep(0.1)
    return False


def test_the_log_settings_change_what_the_server_logs(service, http, grpc):
    settings = http.get_log_settings(headers=http_auth())
    assert settings["log_info"] is True and settings["log_verbose_level"] == 0  # the service's log_level: info
    quiet, loud = f"quiet-{uuid.uuid4().hex}", f"loud-{uuid.uuid4().hex}"

    # info off: the access log (info records) stops
    assert http.update_log_settings({"log_info": False}, headers=http_auth())["log_info"] is False
    assert httpx.get(f"{service.url}/v2/models/{quiet}", headers=http_auth(), timeout=30).status_code == 404
    # verbose on, over gRPC: info records again, and debug ones (one line a finished inference)
    answer = grpc.update_log_settings({"log_verbose_level": 1}, headers=GRPC_AUTH, as_json=True)["settings"]
    assert answer["log_verbose_level"] == {"uint32_param": 1} and answer["log_info"] == {"bool_param": True}
    assert httpx.get(f"{service.url}/v2/models/{loud}", headers=http_auth(), timeout=30).status_code == 404
    assert _logged(service, loud), service.log()[-2000:]
    assert quiet not in service.log()  # logged after the loud one would be out of order: it never was
    infer_once(http)
    assert _logged(service, f"DEBUG service.dataplane: inference {REFINER_NAME}: 1 frames"), service.log()[-2000:]

    # back to the service's level, and a value the protocol does not take: 400 naming it
    back = http.update_log_settings({"log_verbose_level": 0}, headers=http_auth())
    assert (back["log_verbose_level"], back["log_info"], back["log_warning"]) == (0, True, True)
    with pytest.raises(triton_http.InferenceServerException) as refused:
        http.update_log_settings({"log_verbose_level": -1}, headers=http_auth())
    assert refused.value.status() == "400" and "log_verbose_level" in refused.value.message()
    assert "Traceback" not in service.log()
