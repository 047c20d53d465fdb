"""The KServe v2 / Triton gRPC protocol of a REAL ``gssc serve`` process (loopback), driven by the
unchanged official client ``tritonclient.grpc`` (the generated stubs it ships where a test needs the
raw messages: typed contents, trailing metadata, the health service).

- full grid (256 x 256 x 32), tiny random-weight models, a real sweep from ../shared/data/real:
  live/ready/metadata/config, ModelInfer labels equal to ``/v1/complete`` for the same settings (raw
  and typed contents), a stream of 3 sweeps answered in order, malformed requests -> INVALID_ARGUMENT;
- small grid (32 x 32 x 16) with a token, batch 1, a queue of 2: the token enforced, a bounded burst
  over the queue limit (OK or RESOURCE_EXHAUSTED, none lost), a deadline shorter than the queue wait
  (DEADLINE_EXCEEDED, the work skipped).
"""

from __future__ import annotations

import collections
import concurrent.futures
import queue
import signal
import threading
import time

import grpc
import httpx
import numpy as np
import pytest

from models.semkitti import GRID_SHAPE, read_bits
from support_service import OCTET_STREAM, REFINER_NAME, SMALL_GRID, metric_value, sparse_occupancy

pytestmark = pytest.mark.slow
tritonclient_grpc = pytest.importorskip("tritonclient.grpc", reason="tritonclient[grpc] is a test extra")
from tritonclient.grpc import service_pb2 as pb  # noqa: E402
from tritonclient.grpc import service_pb2_grpc as pb_grpc  # noqa: E402
from tritonclient.utils import InferenceServerException  # noqa: E402

TIMEOUT_S = 300
TOKEN = "grpc-secret"
AUTH = {"authorization": f"Bearer {TOKEN}"}
SWEEPS = ("000000", "000005", "000010")
METHOD = "/inference.GRPCInferenceService/"


@pytest.fixture(scope="module")
def sweeps(mini_root) -> dict[str, np.ndarray]:
    return {s: read_bits(mini_root / "sequences" / "08" / "voxels" / f"{s}.bin") for s in SWEEPS}


@pytest.fixture(scope="module")
def grpc_service(start_service, tiny_repository_full_grid):
    return start_service(tiny_repository_full_grid, warmup_runs=0, torch_threads=2, grpc=True)


@pytest.fixture(scope="module")
def client(grpc_service):
    c = tritonclient_grpc.InferenceServerClient(url=f"127.0.0.1:{grpc_service.settings['grpc_port']}")
    yield c
    c.close()


@pytest.fixture(scope="module")
def rest_labels(grpc_service, sweeps) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """/v1/complete on the same server with the same settings (steps=1): labels and BEV per sweep."""
    x, y, z = GRID_SHAPE
    out = {}
    for name, sweep in sweeps.items():
        response = httpx.post(
            f"{grpc_service.url}/v1/complete",
            content=np.packbits(sweep.reshape(-1)).tobytes(),
            params={"outputs": "labels,bev", "steps": 1},
            timeout=TIMEOUT_S,
            headers=OCTET_STREAM,
        )
        assert response.status_code == 200, response.text
        body = response.content
        out[name] = (
            np.frombuffer(body[: x * y * z], np.uint8).reshape(GRID_SHAPE),
            np.frombuffer(body[x * y * z :], np.uint8).reshape(GRID_SHAPE[:2]),
        )
    return out


def packed_input(sweep: np.ndarray):
    packed = np.packbits(sweep.reshape(-1))[None]
    tensor = tritonclient_grpc.InferInput("occupancy", list(packed.shape), "UINT8")
    tensor.set_data_from_numpy(packed)
    return tensor


def outputs(*names: str):
    return [tritonclient_grpc.InferRequestedOutput(n) for n in names]


def status_of(exc: InferenceServerException) -> str:
    return str(exc.status()).removeprefix("StatusCode.")


def test_live_ready_metadata_config_and_health(grpc_service, client):
    assert client.is_server_live() and client.is_server_ready() and client.is_model_ready(REFINER_NAME)
    server = client.get_server_metadata(as_json=True)
    assert server["name"] == "gssc-serve" and "binary_tensor_data" in server["extensions"]
    meta = client.get_model_metadata(REFINER_NAME, as_json=True)
    http_meta = httpx.get(f"{grpc_service.url}/v2/models/{REFINER_NAME}", timeout=30).json()
    assert meta["name"] == REFINER_NAME and meta["versions"] == ["1"] and meta["platform"] == "python"
    for kind in ("inputs", "outputs"):  # the same tensors as the HTTP protocol's metadata
        assert [(t["name"], t["datatype"], [int(d) for d in t["shape"]]) for t in meta[kind]] == [
            (t["name"], t["datatype"], t["shape"]) for t in http_meta[kind]
        ]
    config = client.get_model_config(REFINER_NAME, as_json=True)["config"]
    assert config["name"] == REFINER_NAME and int(config["max_batch_size"]) >= 1
    assert {i["name"] for i in config["input"]} == {"occupancy", "scan", "base_labels"}
    assert all(i.get("optional") for i in config["input"])
    assert {o["name"] for o in config["output"]} == {"labels", "bev", "base_labels", "confidence"}
    labels = next(o for o in config["output"] if o["name"] == "labels")
    assert labels["data_type"] == "TYPE_UINT8" and [int(d) for d in labels["dims"]] == list(GRID_SHAPE)
    for call in (
        lambda: client.get_model_metadata("no-such-model"),
        lambda: client.get_model_config("no-such-model"),
        lambda: client.is_model_ready("no-such-model"),
    ):
        with pytest.raises(InferenceServerException) as err:
            call()
        assert status_of(err.value) == "NOT_FOUND" and "unknown model 'no-such-model'" in err.value.message()

    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(f"127.0.0.1:{grpc_service.settings['grpc_port']}") as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        for service in ("", "inference.GRPCInferenceService"):
            answer = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=30)
            assert answer.status == health_pb2.HealthCheckResponse.SERVING
    metrics = httpx.get(f"{grpc_service.url}/metrics", timeout=30).text
    assert metric_value(metrics, "gssc_requests_total", route=METHOD + "ServerLive", status="OK", protocol="grpc") >= 1
    assert (
        metric_value(
            metrics,
            "gssc_requests_total",
            route=METHOD + "ModelMetadata",
            model="",
            status="NOT_FOUND",
            protocol="grpc",
        )
        >= 1
    )
    assert (
        metric_value(metrics, "gssc_requests_total", route="/v2/models/{name}", model="", status="200", protocol="http")
        >= 1
    )


def test_model_infer_labels_equal_v1_complete(client, sweeps, rest_labels):
    sweep = sweeps["000000"]
    result = client.infer(
        REFINER_NAME,
        [packed_input(sweep)],
        outputs=outputs("labels", "bev"),
        parameters={"steps": 1},
        request_id="sweep-0",
        client_timeout=TIMEOUT_S,
    )
    labels, bev = result.as_numpy("labels"), result.as_numpy("bev")
    assert labels.shape == (1, *GRID_SHAPE) and labels.dtype == np.uint8 and bev.shape == (1, *GRID_SHAPE[:2])
    assert (labels > 0).sum() > 0
    np.testing.assert_array_equal(labels[0], rest_labels["000000"][0])
    np.testing.assert_array_equal(bev[0], rest_labels["000000"][1])
    response = result.get_response(as_json=True)
    assert response["id"] == "sweep-0" and response["model_name"] == REFINER_NAME
    assert response["parameters"]["steps"]["int64_param"] == "1"
    assert "timing_total_s" in response["parameters"]

    # raw ids (UINT16) and the confidence of the same request
    result = client.infer(
        REFINER_NAME,
        [packed_input(sweep)],
        outputs=outputs("labels", "confidence"),
        parameters={"steps": 1, "encoding": "raw"},
        client_timeout=TIMEOUT_S,
    )
    assert result.as_numpy("labels").dtype == np.uint16
    assert result.as_numpy("confidence").shape == (1, *GRID_SHAPE)
    assert result.as_numpy("confidence").dtype == np.float32


def test_model_infer_typed_contents(grpc_service, sweeps, rest_labels):
    """Typed contents (BOOL, one voxel each) instead of raw_input_contents: the same labels."""
    sweep = sweeps["000005"]
    request = pb.ModelInferRequest(model_name=REFINER_NAME, id="typed")
    tensor = request.inputs.add(name="occupancy", datatype="BOOL", shape=[1, *GRID_SHAPE])
    tensor.contents.bool_contents.extend(sweep.reshape(-1).astype(bool).tolist())
    request.parameters["steps"].int64_param = 1
    request.outputs.add(name="labels")
    with grpc.insecure_channel(
        f"127.0.0.1:{grpc_service.settings['grpc_port']}", options=[("grpc.max_receive_message_length", 1 << 30)]
    ) as channel:
        response, call = pb_grpc.GRPCInferenceServiceStub(channel).ModelInfer.with_call(request, timeout=TIMEOUT_S)
    trailing = dict(call.trailing_metadata())
    assert trailing["x-gssc-model"] == REFINER_NAME and trailing["x-gssc-steps"] == "1"
    assert "total;dur=" in trailing["server-timing"]
    assert [o.name for o in response.outputs] == ["labels"] and list(response.outputs[0].shape) == [1, *GRID_SHAPE]
    labels = np.frombuffer(response.raw_output_contents[0], np.uint8).reshape(GRID_SHAPE)
    np.testing.assert_array_equal(labels, rest_labels["000005"][0])


def test_stream_of_three_sweeps_answered_in_order(client, sweeps, rest_labels):
    answers: queue.Queue = queue.Queue()
    client.start_stream(callback=lambda result, error: answers.put((result, error)), stream_timeout=TIMEOUT_S)
    try:
        for name in SWEEPS:
            client.async_stream_infer(
                REFINER_NAME,
                [packed_input(sweeps[name])],
                outputs=outputs("labels"),
                parameters={"steps": 1},
                request_id=name,
            )
        # a bad request inside the stream is answered with its error; the stream goes on
        client.async_stream_infer(
            REFINER_NAME, [packed_input(sweeps["000000"])], parameters={"steps": "one"}, request_id="bad"
        )
        client.async_stream_infer(
            REFINER_NAME,
            [packed_input(sweeps["000000"])],
            outputs=outputs("labels"),
            parameters={"steps": 1},
            request_id="after",
        )
        got = [answers.get(timeout=TIMEOUT_S) for _ in range(len(SWEEPS) + 2)]
    finally:
        client.stop_stream()
    for name, (result, error) in zip(SWEEPS, got):
        assert error is None, error
        assert result.get_response().id == name
        np.testing.assert_array_equal(result.as_numpy("labels")[0], rest_labels[name][0])
    bad_result, bad_error = got[3]
    assert bad_error is not None and "INVALID_ARGUMENT" in bad_error.message()
    assert "parameter steps must be an integer" in bad_error.message()
    after, after_error = got[4]
    assert after_error is None and after.get_response().id == "after"
    np.testing.assert_array_equal(after.as_numpy("labels")[0], rest_labels["000000"][0])


def _input(name: str, array: np.ndarray, datatype: str, shape=None):
    tensor = tritonclient_grpc.InferInput(name, list(array.shape), datatype)
    tensor.set_data_from_numpy(array)
    if shape is not None:
        tensor.set_shape(shape)
    return tensor


def test_malformed_requests_are_invalid_argument_and_the_server_still_serves(grpc_service, client, sweeps):
    packed = np.packbits(sweeps["000000"].reshape(-1))[None]
    good = [packed_input(sweeps["000000"])]
    cases = {
        "FP32 occupancy": (
            [_input("occupancy", packed.astype(np.float32), "FP32")],
            {},
            None,
            "input 'occupancy' must be UINT8 (packed bits) or BOOL",
        ),
        "short occupancy": (
            [_input("occupancy", packed[:, :1000], "UINT8")],
            {},
            None,
            "input 'occupancy': shape [1, 1000] is not [B, 262144]",
        ),
        "shape and data disagree": (
            [_input("occupancy", packed, "UINT8", shape=[1, 1000])],
            {},
            None,
            "does not match shape [1, 1000]",
        ),
        "unknown input": ([_input("points", packed, "UINT8")], {}, None, "unknown input 'points'"),
        "unknown parameter": (good, {"stepz": 1}, None, "unknown request parameters ['stepz']"),
        "steps not a number": (good, {"steps": "many"}, None, "parameter steps must be an integer"),
        "steps out of range": (good, {"steps": 1000}, None, "steps must lie in 0..100"),
        "bad encoding": (good, {"encoding": "utf8"}, None, "parameter encoding must be 'train' or 'raw'"),
        "unknown output": (good, {}, outputs("logits"), "logits"),
        "bad tta": (good, {"tta": "d8"}, None, "tta must be one of"),
        "scan of 3 columns": (
            [_input("scan", np.zeros((10, 3), np.float32), "FP32")],
            {},
            None,
            "input 'scan': shape [10, 3] is not [N, 4]",
        ),
        "confidence at steps 0": (
            good,
            {"steps": 0},
            outputs("confidence"),
            "confidence needs at least one refiner step",
        ),
    }
    for what, (inputs, parameters, requested, message) in cases.items():
        with pytest.raises(InferenceServerException) as err:
            client.infer(
                REFINER_NAME, inputs, outputs=requested, parameters=parameters or None, client_timeout=TIMEOUT_S
            )
        assert status_of(err.value) == "INVALID_ARGUMENT", (what, err.value)
        assert message in err.value.message(), (what, err.value.message())
    with pytest.raises(InferenceServerException) as err:
        client.infer("no-such-model", good, client_timeout=TIMEOUT_S)
    assert status_of(err.value) == "NOT_FOUND"

    # raw messages the official client never builds: contents in the wrong field, raw and typed at once
    request = pb.ModelInferRequest(model_name=REFINER_NAME)
    request.inputs.add(name="occupancy", datatype="UINT8", shape=[1, 4]).contents.fp32_contents.extend([1, 2, 3, 4])
    wrong_field = request
    both = pb.ModelInferRequest(model_name=REFINER_NAME)
    both.inputs.add(name="occupancy", datatype="UINT8", shape=[1, 4]).contents.uint_contents.extend([1, 2, 3, 4])
    both.raw_input_contents.append(b"\0" * 4)
    with grpc.insecure_channel(f"127.0.0.1:{grpc_service.settings['grpc_port']}") as channel:
        stub = pb_grpc.GRPCInferenceServiceStub(channel)
        for request, message in (
            (wrong_field, "UINT8 data goes in contents.uint_contents, got contents.fp32_contents"),
            (both, "both raw_input_contents and typed contents"),
        ):
            with pytest.raises(grpc.RpcError) as err:
                stub.ModelInfer(request, timeout=60)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and message in err.value.details()

    assert grpc_service.alive() and client.is_server_ready()
    result = client.infer(
        REFINER_NAME, good, outputs=outputs("labels"), parameters={"steps": 1}, client_timeout=TIMEOUT_S
    )
    assert result.as_numpy("labels").shape == (1, *GRID_SHAPE)
    metrics = httpx.get(f"{grpc_service.url}/metrics", timeout=30).text
    assert (
        metric_value(
            metrics, "gssc_requests_total", route=METHOD + "ModelInfer", status="INVALID_ARGUMENT", protocol="grpc"
        )
        >= len(cases) + 2
    )
    assert "Traceback" not in grpc_service.log()


# ---------------------------------------------------------------------------------------------
# limits, on a small grid behind a token


@pytest.fixture(scope="module")
def small_service(start_service, tiny_repository_small_grid):
    return start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        max_batch_size=1,
        max_wait_ms=0,
        queue_size=2,
        warmup_runs=1,
        torch_threads=1,
        api_token=TOKEN,
        grpc=True,
    )


@pytest.fixture(scope="module")
def small_input():
    packed = np.packbits(sparse_occupancy(SMALL_GRID, seed=3))[None]
    return lambda: _input("occupancy", packed, "UINT8")


def small_client(service):
    return tritonclient_grpc.InferenceServerClient(url=f"127.0.0.1:{service.settings['grpc_port']}")


def test_the_token_is_enforced(small_service, small_input):
    client = small_client(small_service)
    try:
        assert client.is_server_live() and client.is_server_ready()  # health stays open, as on HTTP
        for headers, message in (
            (None, "missing bearer token"),
            ({"authorization": "Bearer wrong"}, "invalid bearer token"),
            ({"authorization": TOKEN}, "missing bearer token"),
        ):
            for call in (
                lambda h=headers: client.get_model_metadata(REFINER_NAME, headers=h),
                lambda h=headers: client.get_server_metadata(headers=h),
                lambda h=headers: client.infer(REFINER_NAME, [small_input()], headers=h, client_timeout=60),
            ):
                with pytest.raises(InferenceServerException) as err:
                    call()
                assert status_of(err.value) == "UNAUTHENTICATED" and message in err.value.message()
        answers: queue.Queue = queue.Queue()
        client.start_stream(callback=lambda result, error: answers.put((result, error)))
        try:  # the server refuses the stream when it opens: the client may already know it is dead
            client.async_stream_infer(REFINER_NAME, [small_input()])
        except InferenceServerException as exc:
            assert "no longer in valid state" in exc.message()
        result, error = answers.get(timeout=60)
        client.stop_stream()
        assert result is None and "UNAUTHENTICATED" in str(error.status())
        assert client.get_model_metadata(REFINER_NAME, headers=AUTH, as_json=True)["name"] == REFINER_NAME
        result = client.infer(REFINER_NAME, [small_input()], headers=AUTH, parameters={"steps": 1}, client_timeout=60)
        assert result.as_numpy("labels").shape == (1, *SMALL_GRID)
    finally:
        client.close()


def _in_flight(service) -> float:
    return metric_value(httpx.get(f"{service.url}/metrics", timeout=10).text, "gssc_requests_in_flight")


def test_burst_over_the_queue_limit_ends_every_request(small_service, small_input):
    """14 concurrent requests (steps=10) against batch 1 and a queue of 2: each ends OK or
    RESOURCE_EXHAUSTED, none is lost; a refusal carries a retry-after hint in trailing metadata."""
    requests = 14
    before = httpx.get(f"{small_service.url}/metrics", timeout=10).text
    statuses: list[str] = []
    lock = threading.Lock()

    def one(i: int) -> None:
        client = small_client(small_service)
        try:
            client.infer(REFINER_NAME, [small_input()], headers=AUTH, parameters={"steps": 10}, client_timeout=120)
            status = "OK"
        except InferenceServerException as exc:
            status = status_of(exc)
            if status == "RESOURCE_EXHAUSTED":
                assert "queue full" in exc.message()
        finally:
            client.close()
        with lock:
            statuses.append(status)

    raw_codes: list[str] = []
    retry_after: list[int] = []
    request = pb.ModelInferRequest(model_name=REFINER_NAME)
    occupancy = small_input()
    request.inputs.append(occupancy._get_tensor())
    request.raw_input_contents.append(occupancy._get_content())
    with concurrent.futures.ThreadPoolExecutor(requests) as pool:
        futures = [pool.submit(one, i) for i in range(requests)]
        deadline = time.monotonic() + 60
        while _in_flight(small_service) < 3 and time.monotonic() < deadline:  # one running, two queued
            time.sleep(0.01)
        # raw calls while the queue is full, until one is refused: its status and trailing metadata
        with grpc.insecure_channel(f"127.0.0.1:{small_service.settings['grpc_port']}") as channel:
            stub = pb_grpc.GRPCInferenceServiceStub(channel)
            while not retry_after and len(raw_codes) < 5:
                try:
                    stub.ModelInfer(request, metadata=tuple(AUTH.items()), timeout=120)
                    raw_codes.append("OK")
                except grpc.RpcError as exc:
                    raw_codes.append(exc.code().name)
                    retry_after.append(int(dict(exc.trailing_metadata() or ())["retry-after"]))
        for future in futures:
            future.result()
    counts = collections.Counter(statuses)
    assert len(statuses) == requests and set(counts) <= {"OK", "RESOURCE_EXHAUSTED"}, counts
    assert counts["OK"] >= 1 and counts["RESOURCE_EXHAUSTED"] >= 1, counts
    assert raw_codes[-1] == "RESOURCE_EXHAUSTED" and set(raw_codes) <= {"OK", "RESOURCE_EXHAUSTED"}, raw_codes
    assert retry_after[0] >= 1
    after = httpx.get(f"{small_service.url}/metrics", timeout=10).text
    raw = collections.Counter(raw_codes)
    for status in ("OK", "RESOURCE_EXHAUSTED"):
        counted = metric_value(
            after,
            "gssc_requests_total",
            route=METHOD + "ModelInfer",
            model=REFINER_NAME,
            status=status,
            protocol="grpc",
        ) - metric_value(
            before,
            "gssc_requests_total",
            route=METHOD + "ModelInfer",
            model=REFINER_NAME,
            status=status,
            protocol="grpc",
        )
        assert counted == counts[status] + raw[status], (status, counted, counts, raw_codes)
    assert metric_value(after, "gssc_requests_in_flight") == 0


def test_a_deadline_shorter_than_the_queue_wait_is_deadline_exceeded_and_skipped(small_service, small_input):
    before = httpx.get(f"{small_service.url}/metrics", timeout=10).text
    batches_before = metric_value(before, "gssc_batch_size_count")
    results: list[str] = []

    def slow() -> None:
        client = small_client(small_service)
        try:
            client.infer(REFINER_NAME, [small_input()], headers=AUTH, parameters={"steps": 25}, client_timeout=120)
            results.append("OK")
        finally:
            client.close()

    blocker = threading.Thread(target=slow)
    blocker.start()
    deadline = time.monotonic() + 60
    while (
        metric_value(httpx.get(f"{small_service.url}/metrics", timeout=10).text, "gssc_batch_size_count")
        < batches_before + 1
    ):
        assert time.monotonic() < deadline, "the first request never started"
        time.sleep(0.01)
    client = small_client(small_service)
    try:
        started = time.monotonic()
        with pytest.raises(InferenceServerException) as err:
            client.infer(REFINER_NAME, [small_input()], headers=AUTH, parameters={"steps": 1}, client_timeout=0.3)
        assert status_of(err.value) == "DEADLINE_EXCEEDED" and time.monotonic() - started < 5
    finally:
        client.close()
    assert blocker.is_alive(), "the blocking request ended before the deadline: the test proves nothing"
    blocker.join(120)
    assert results == ["OK"]
    time.sleep(0.5)  # give the worker the chance to (wrongly) run the expired request
    after = httpx.get(f"{small_service.url}/metrics", timeout=10).text
    assert metric_value(after, "gssc_batch_size_count") == batches_before + 1  # only the blocker's batch ran
    assert (
        metric_value(
            after,
            "gssc_requests_total",
            route=METHOD + "ModelInfer",
            model=REFINER_NAME,
            status="DEADLINE_EXCEEDED",
            protocol="grpc",
        )
        == metric_value(
            before,
            "gssc_requests_total",
            route=METHOD + "ModelInfer",
            model=REFINER_NAME,
            status="DEADLINE_EXCEEDED",
            protocol="grpc",
        )
        + 1
    )
    assert metric_value(after, "gssc_requests_in_flight") == 0


def test_unavailable_while_starting(start_service, tiny_repository_small_grid, small_input):
    """Listening from startup: UNAVAILABLE (with a retry hint) and NOT_SERVING until the models are warm."""
    service = start_service(
        tiny_repository_small_grid, grid_shape=SMALL_GRID, warmup_runs=0, warmup_delay_s=60, wait_ready=False, grpc=True
    )
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    client = small_client(service)
    try:
        assert client.is_server_live() and not client.is_server_ready()
        assert not client.is_model_ready(REFINER_NAME)
        with pytest.raises(InferenceServerException) as err:
            client.infer(REFINER_NAME, [small_input()], client_timeout=30)
        assert status_of(err.value) == "UNAVAILABLE" and "still loading" in err.value.message()
        with grpc.insecure_channel(f"127.0.0.1:{service.settings['grpc_port']}") as channel:
            answer = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=30)
            assert answer.status == health_pb2.HealthCheckResponse.NOT_SERVING
            request = pb.ModelInferRequest(model_name=REFINER_NAME)
            tensor = small_input()
            request.inputs.append(tensor._get_tensor())
            request.raw_input_contents.append(tensor._get_content())
            with pytest.raises(grpc.RpcError) as raw:
                pb_grpc.GRPCInferenceServiceStub(channel).ModelInfer(request, timeout=30)
            assert raw.value.code() == grpc.StatusCode.UNAVAILABLE
            assert int(dict(raw.value.trailing_metadata())["retry-after"]) >= 1
    finally:
        client.close()
    assert service.stop() == 0


def test_largest_messages_fit(grpc_service, sweeps):
    """Above gRPC's 4 MiB default both ways: a sweep with UINT16 base labels as typed contents in,
    every output of the full grid as raw ids out (labels, base labels, BEV, FP32 confidence)."""
    sweep = sweeps["000010"]
    request = pb.ModelInferRequest(model_name=REFINER_NAME)
    occupancy = request.inputs.add(name="occupancy", datatype="BOOL", shape=[1, *GRID_SHAPE])
    occupancy.contents.bool_contents.extend(sweep.reshape(-1).astype(bool).tolist())
    base = request.inputs.add(name="base_labels", datatype="UINT16", shape=[1, *GRID_SHAPE])
    base.contents.uint_contents.extend(np.where(sweep, 40, 0).reshape(-1).tolist())  # 40: raw id of road
    assert request.ByteSize() > 4 << 20
    request.parameters["steps"].int64_param = 1
    request.parameters["encoding"].string_param = "raw"
    for name in ("labels", "base_labels", "bev", "confidence"):
        request.outputs.add(name=name)
    with grpc.insecure_channel(
        f"127.0.0.1:{grpc_service.settings['grpc_port']}", options=[("grpc.max_receive_message_length", 1 << 30)]
    ) as channel:
        response = pb_grpc.GRPCInferenceServiceStub(channel).ModelInfer(request, timeout=TIMEOUT_S)
    assert response.ByteSize() > 16 << 20
    arrays = {
        o.name: np.frombuffer(raw, {"UINT16": "<u2", "FP32": "<f4"}[o.datatype]).reshape(list(o.shape))
        for o, raw in zip(response.outputs, response.raw_output_contents)
    }
    assert arrays["labels"].shape == (1, *GRID_SHAPE) and arrays["bev"].shape == (1, *GRID_SHAPE[:2])
    assert np.array_equal(arrays["base_labels"][0], np.where(sweep, 40, 0))
    assert np.all((arrays["confidence"] >= 0) & (arrays["confidence"] <= 1))


def test_drain_answers_accepted_calls_and_refuses_new_ones(start_service, tiny_repository_small_grid, small_input):
    service = start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        max_batch_size=1,
        queue_size=8,
        warmup_runs=0,
        torch_threads=1,
        drain_timeout_s=60,
        grpc=True,
    )
    results: list[str] = []

    def slow() -> None:
        c = small_client(service)
        try:
            c.infer(REFINER_NAME, [small_input()], parameters={"steps": 15}, client_timeout=120)
            results.append("OK")
        except InferenceServerException as exc:
            results.append(status_of(exc))
        finally:
            c.close()

    threads = [threading.Thread(target=slow) for _ in range(2)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 60
    while _in_flight(service) < 2:
        assert time.monotonic() < deadline, "the two calls were never in flight together"
        time.sleep(0.01)
    service.process.send_signal(signal.SIGTERM)
    refused = None
    c = small_client(service)
    try:
        while refused is None and time.monotonic() < deadline:
            try:
                c.infer(REFINER_NAME, [small_input()], parameters={"steps": 1}, client_timeout=30)
            except InferenceServerException as exc:
                refused = exc
    finally:
        c.close()
    assert refused is not None and status_of(refused) == "UNAVAILABLE", refused
    assert "shutting down" in refused.message()
    for t in threads:
        t.join(120)
    assert results == ["OK", "OK"]
    assert service.process.wait(60) == 0
