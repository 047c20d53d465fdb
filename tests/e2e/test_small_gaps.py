"""The small gaps of issue 27, against a REAL ``gssc serve`` process (32 x 32 x 16 grid, random-weight
models, a token, gRPC on):

- a gRPC message that does not decode is INVALID_ARGUMENT naming the message, counted, no traceback
  (grpc's own answer was UNKNOWN ``Unexpected <class DecodeError>`` with an ERROR traceback); in a
  stream, that item's ``error_message`` while the stream goes on;
- the protocol's RPCs the service does not implement answer UNIMPLEMENTED with a sentence naming the
  RPC (UNAUTHENTICATED first without the token), counted, no traceback;
- a stream item whose client left is counted CANCELLED, one whose deadline passed DEADLINE_EXCEEDED,
  not OK;
- the token query parameter in any spelling (``?%74oken=``) opens the viewer and never reaches the
  access log in clear.
"""

from __future__ import annotations

import queue
import socket
import threading
import time

import grpc
import httpx
import numpy as np
import pytest

from service.security import RedactTokenFilter
from support_service import REFINER_NAME, SMALL_GRID, metric_value, sparse_occupancy

pytestmark = pytest.mark.slow
pb = pytest.importorskip("tritonclient.grpc.service_pb2", reason="tritonclient[grpc] is a test extra")
pb_grpc = pytest.importorskip("tritonclient.grpc.service_pb2_grpc")

TOKEN = "gap-secret-4711"
AUTH = (("authorization", f"Bearer {TOKEN}"),)
METHOD = "/inference.GRPCInferenceService/"
CORRUPT = b"\x0a\xff"  # field 1 (model_name), a length that runs past the end
LONG_STEPS = 40  # several seconds on the shared CPU: the stream is cut while it runs


@pytest.fixture(scope="module")
def service(start_service, tiny_repository_small_grid):
    return start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        warmup_runs=1,
        torch_threads=1,
        max_batch_size=1,
        api_token=TOKEN,
        grpc=True,
    )


@pytest.fixture(scope="module")
def channel(service):
    with grpc.insecure_channel(f"127.0.0.1:{service.settings['grpc_port']}") as c:
        yield c


def metrics(service) -> str:
    return httpx.get(f"{service.url}/metrics", timeout=10).text


def counted(text: str, method: str, status: str, model: str = "") -> float:
    return metric_value(text, "gssc_requests_total", route=METHOD + method, model=model, status=status, protocol="grpc")


def infer_request(steps: int) -> pb.ModelInferRequest:
    packed = np.packbits(sparse_occupancy(SMALL_GRID, seed=11).reshape(-1))
    request = pb.ModelInferRequest(model_name=REFINER_NAME)
    request.inputs.add(name="occupancy", datatype="UINT8", shape=[1, packed.size])
    request.raw_input_contents.append(packed.tobytes())
    request.parameters["steps"].int64_param = steps
    return request


def test_an_undecodable_message_is_invalid_argument_and_counted(service, channel):
    before = metrics(service)
    raw_infer = channel.unary_unary(METHOD + "ModelInfer")  # no serializers: the bytes go out as they are
    with pytest.raises(grpc.RpcError) as refused:
        raw_infer(CORRUPT, metadata=AUTH, timeout=30)
    assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT, refused.value
    assert "not a valid inference.ModelInferRequest message" in refused.value.details()
    with pytest.raises(grpc.RpcError) as unauthenticated:
        raw_infer(CORRUPT, timeout=30)
    assert unauthenticated.value.code() == grpc.StatusCode.UNAUTHENTICATED
    # in a stream: that item's error, and the stream goes on
    raw_stream = channel.stream_stream(
        METHOD + "ModelStreamInfer", response_deserializer=pb.ModelStreamInferResponse.FromString
    )
    answers = list(raw_stream(iter([CORRUPT, infer_request(1).SerializeToString()]), metadata=AUTH, timeout=60))
    assert answers[0].error_message.startswith("INVALID_ARGUMENT: the request is not a valid"), answers[0]
    assert not answers[1].error_message and answers[1].infer_response.outputs[0].name == "labels"
    after = metrics(service)
    assert counted(after, "ModelInfer", "INVALID_ARGUMENT") == counted(before, "ModelInfer", "INVALID_ARGUMENT") + 1
    assert counted(after, "ModelInfer", "UNAUTHENTICATED") == counted(before, "ModelInfer", "UNAUTHENTICATED") + 1
    assert counted(after, "ModelStreamInfer", "INVALID_ARGUMENT") == (
        counted(before, "ModelStreamInfer", "INVALID_ARGUMENT") + 1
    )
    assert "Traceback" not in service.log() and "DecodeError" not in service.log()


def test_an_unimplemented_rpc_answers_a_sentence_without_traceback(service, channel):
    stub = pb_grpc.GRPCInferenceServiceStub(channel)
    before = metrics(service)
    for method, message in (
        ("TraceSetting", pb.TraceSettingRequest()),
        ("SystemSharedMemoryStatus", pb.SystemSharedMemoryStatusRequest()),
    ):
        call = getattr(stub, method)
        with pytest.raises(grpc.RpcError) as unauthenticated:
            call(message, timeout=30)
        assert unauthenticated.value.code() == grpc.StatusCode.UNAUTHENTICATED
        with pytest.raises(grpc.RpcError) as refused:
            call(message, metadata=AUTH, timeout=30)
        assert refused.value.code() == grpc.StatusCode.UNIMPLEMENTED
        details = refused.value.details()
        assert details.startswith(f"inference.GRPCInferenceService/{method}: "), details
        assert "not offered by gssc-serve" in details, details
        assert "ModelInfer" in details, details  # what it does implement
    after = metrics(service)
    for method in ("TraceSetting", "SystemSharedMemoryStatus"):
        assert counted(after, method, "UNIMPLEMENTED") == counted(before, method, "UNIMPLEMENTED") + 1
    assert "Traceback" not in service.log() and "NotImplementedError" not in service.log()


def _wait_for(predicate, what: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, what
        time.sleep(0.02)


def test_stream_items_are_counted_by_their_real_status(service, channel):
    stub = pb_grpc.GRPCInferenceServiceStub(channel)
    before = metrics(service)
    hold = threading.Event()

    def one_then_hold():  # the stream stays open: the item is answered, or the call ends
        yield infer_request(LONG_STEPS)
        hold.wait(120)

    # the client leaves while its item runs
    call = stub.ModelStreamInfer(one_then_hold(), metadata=AUTH)
    _wait_for(lambda: metric_value(metrics(service), "gssc_requests_in_flight") >= 1, "the item never ran")
    call.cancel()
    _wait_for(
        lambda: (
            counted(metrics(service), "ModelStreamInfer", "CANCELLED", REFINER_NAME)
            == counted(before, "ModelStreamInfer", "CANCELLED", REFINER_NAME) + 1
        ),
        f"the cancelled item was not counted CANCELLED:\n{metrics(service)[-3000:]}",
    )
    # its deadline passes while it runs
    _wait_for(lambda: metric_value(metrics(service), "gssc_requests_in_flight") == 0, "the first item never ended")
    answers: queue.Queue = queue.Queue()
    overdue = stub.ModelStreamInfer(one_then_hold(), metadata=AUTH, timeout=1.5)
    threading.Thread(target=lambda: answers.put(_code_of(overdue)), daemon=True).start()
    assert answers.get(timeout=60) == grpc.StatusCode.DEADLINE_EXCEEDED
    _wait_for(
        lambda: (
            counted(metrics(service), "ModelStreamInfer", "DEADLINE_EXCEEDED", REFINER_NAME)
            == counted(before, "ModelStreamInfer", "DEADLINE_EXCEEDED", REFINER_NAME) + 1
        ),
        f"the overdue item was not counted DEADLINE_EXCEEDED:\n{metrics(service)[-3000:]}",
    )
    hold.set()
    assert counted(metrics(service), "ModelStreamInfer", "OK", REFINER_NAME) == counted(
        before, "ModelStreamInfer", "OK", REFINER_NAME
    )


def _code_of(call) -> grpc.StatusCode:
    try:
        for _ in call:
            pass
    except grpc.RpcError as exc:
        return exc.code()
    return grpc.StatusCode.OK


def _raw_get(service, target: str) -> bytes:
    with socket.create_connection(("127.0.0.1", service.port), timeout=30) as sock:
        sock.sendall(f"GET {target} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n".encode())
        answer = b""
        while chunk := sock.recv(1 << 16):
            answer += chunk
    return answer


@pytest.mark.parametrize("name", ["token", "%74oken", "tok%65n", "TOKEN", "%54oken"])
def test_the_token_parameter_in_any_spelling_opens_the_viewer_and_is_redacted(service, name):
    answer = _raw_get(service, f"/viewer?{name}={TOKEN}")
    assert answer.startswith(b"HTTP/1.1 200"), answer[:300]
    assert _raw_get(service, f"/viewer?{name}=wrong").startswith(b"HTTP/1.1 401")
    _wait_for(lambda: f"/viewer?{name}=<redacted>" in service.log(), "no access log line for the visit", 10)
    assert TOKEN not in service.log()


@pytest.mark.parametrize(
    "path,redacted",
    [
        ("/viewer?%74oken=abc&x=1", "/viewer?%74oken=<redacted>&x=1"),
        ("/docs?a=b&TOK%45N=abc", "/docs?a=b&TOK%45N=<redacted>"),
        ("/docs?tokens=abc", "/docs?tokens=abc"),
        ("/viewer?to+ken=abc", "/viewer?to+ken=abc"),
    ],
)
def test_redaction_matches_the_parameter_as_the_token_check_decodes_it(path, redacted):
    import logging

    record = logging.LogRecord("uvicorn.access", logging.INFO, "", 0, "%s %s", ("GET", path), None)
    RedactTokenFilter().filter(record)
    assert record.args == ("GET", redacted)
