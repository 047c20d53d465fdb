"""Bounded work per request, against a REAL uvicorn process (small 32 x 32 x 16 grid, random-weight
models):

- no body holds the event loop. The JSON nesting pre-check is linear in the body's length and every
  body is parsed in a worker thread, so the body that froze the server for 41 s (``{"a":"`` then
  64,000 escaped quotes) is answered 400 at once, and ``/livez`` keeps answering while a 1 MiB
  hostile body is checked;
- a compute budget: a request priced (from the step time measured at warm-up) over
  ``max_request_cost`` is refused with 422 naming the limit, on ``/v1``, OIP ``/v2`` and gRPC
  (INVALID_ARGUMENT), before anything is queued; so are outputs that need a step with steps=0 and
  blank output names: no batch runs for any of them.
"""

from __future__ import annotations

import contextlib
import gc
import select
import socket
import time

import grpc
import httpx
import numpy as np
import pytest

from support_service import OCTET_STREAM, REFINER_NAME, SMALL_GRID, answer_of, error_of, metric_value, sparse_occupancy

pytestmark = pytest.mark.serial
INFER = f"/v2/models/{REFINER_NAME}/infer"
LOOP_BOUND_S = 0.050
ESCAPED_QUOTES_128K = b'{"a":"' + b'\\"' * 64_000 + b"}"
ESCAPED_QUOTES_1M = b'{"a":"' + b'\\"' * (1 << 19) + b"}"
BUDGET_S = 8.0  # here steps=1 costs about 0.2 s, steps=100 x 8 views about 75 s: the limit holds 9x either way
OVER_BUDGET = {"steps": 100, "tta": "d4"}


@pytest.fixture(scope="module")
def service(start_service, tiny_repository_small_grid):
    return start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        warmup_runs=1,  # the warm-up measures the step time the budget prices with
        torch_threads=1,
        max_request_cost=BUDGET_S,
        grpc=True,
    )


@pytest.fixture(scope="module")
def packed() -> bytes:
    return np.packbits(sparse_occupancy(SMALL_GRID, seed=5).reshape(-1)).tobytes()


def batches_run(client) -> float:
    return metric_value(client.get("/metrics").text, "gssc_batch_size_count")


def oip_body(packed: bytes, parameters: dict, outputs: list[str] | None = None) -> dict:
    body = {
        "parameters": parameters,
        "inputs": [{"name": "occupancy", "shape": [1, len(packed)], "datatype": "UINT8", "data": list(packed)}],
    }
    if outputs is not None:
        body["outputs"] = [{"name": n} for n in outputs]
    return body


@pytest.fixture(scope="module")
def client(service):
    with httpx.Client(base_url=service.url, timeout=60) as c:
        c.get("/livez")  # the connection is open and each route has run once before anything is timed
        for path in ("/v1/complete", INFER):
            c.post(path, content=b"{", headers={"Content-Type": "application/json"})
        yield c


@contextlib.contextmanager
def collections_paused_here():
    """No automatic garbage collection in this (the client's) process meanwhile: pytest holds torch and
    every collected test, and a full collection here, 160-170 ms, would be counted as the server's
    latency (it was, in every failure of the 50 ms bound: the slow probe was always the one under way
    when the test process collected). What is measured is the server alone."""
    gc.collect()
    resume = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if resume:
            gc.enable()


def timed(call) -> tuple[httpx.Response, float]:
    with collections_paused_here():
        started = time.perf_counter()
        response = call()
        return response, time.perf_counter() - started


@pytest.mark.parametrize("path", ["/v1/complete", INFER])
def test_the_128_kb_escaped_quote_body_is_answered_at_once(client, path):
    response, seconds = timed(
        lambda: client.post(path, content=ESCAPED_QUOTES_128K, headers={"Content-Type": "application/json"})
    )
    assert "malformed JSON" in error_of(response, 400)
    assert seconds < LOOP_BOUND_S, f"{seconds * 1000:.1f} ms"


@pytest.mark.parametrize(
    "body",
    [
        ESCAPED_QUOTES_1M,
        b"[" * (1 << 20),
        b'{"a":[' + b"0," * ((1 << 19) - 4) + b"0]}",
        b'{"a":[' + b"[]," * (1 << 18) + b"0]}",  # 260,000 lists: garbage collections (the models are frozen)
    ],
    ids=["escaped-quotes", "brackets", "numbers", "lists"],
)
def test_livez_answers_while_a_1_mib_hostile_body_is_checked(service, client, body):
    """The body goes out over a raw socket but for its last byte; that byte starts the server's check,
    and ``/livez`` is probed over another connection until the hostile request's answer arrives."""
    head = (
        f"POST /v1/complete HTTP/1.1\r\nHost: 127.0.0.1:{service.port}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n"
    ).encode()
    with socket.create_connection(("127.0.0.1", service.port), timeout=30) as sock, collections_paused_here():
        sock.sendall(head + body[:-1])
        client.get("/livez")  # the upload is under way: the server has read the headers
        sock.sendall(body[-1:])
        probes = []
        while True:
            started = time.perf_counter()
            response = client.get("/livez", timeout=5)
            probes.append(time.perf_counter() - started)
            assert response.status_code == 200
            if select.select([sock], [], [], 0)[0]:
                break
        status, _, answer = answer_of(sock)  # read until the server closes: the whole answer
    assert 400 <= status < 500, (status, answer)
    assert "error" in answer
    assert max(probes) < LOOP_BOUND_S, [f"{p * 1000:.1f} ms" for p in probes]


def grpc_infer(service, packed: bytes, parameters: dict, outputs: tuple[str, ...] = ("labels",)):
    from tritonclient.grpc import service_pb2 as pb
    from tritonclient.grpc import service_pb2_grpc as pb_grpc

    request = pb.ModelInferRequest(model_name=REFINER_NAME)
    tensor = request.inputs.add(name="occupancy", datatype="UINT8", shape=[1, len(packed)])
    tensor.contents.uint_contents.extend(packed)
    for key, value in parameters.items():
        if isinstance(value, int):
            request.parameters[key].int64_param = value
        else:
            request.parameters[key].string_param = value
    for name in outputs:
        request.outputs.add(name=name)
    with grpc.insecure_channel(f"127.0.0.1:{service.settings['grpc_port']}") as channel:
        return pb_grpc.GRPCInferenceServiceStub(channel).ModelInfer(request, timeout=30)


def test_a_request_over_the_compute_budget_is_422_naming_the_limit(service, client, packed):
    pytest.importorskip("tritonclient.grpc", reason="tritonclient[grpc] is a test extra")
    before = batches_run(client)
    messages = [
        error_of(client.post("/v1/complete", content=packed, params=OVER_BUDGET, headers=OCTET_STREAM), 422),
        error_of(client.post(INFER, json=oip_body(packed, OVER_BUDGET)), 422),
    ]
    with pytest.raises(grpc.RpcError) as refused:
        grpc_infer(service, packed, OVER_BUDGET)
    assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    messages.append(refused.value.details())
    for message in messages:
        assert "GSSC_MAX_REQUEST_COST" in message and f"limit of {BUDGET_S:g} s" in message, message
        assert "steps=100, tta=d4" in message and "8 views x (" in message and "+ 100 steps x" in message, message
    assert batches_run(client) == before  # refused before it was queued
    # within the budget: served, on every transport
    assert client.post("/v1/complete", content=packed, params={"steps": 1}, headers=OCTET_STREAM).status_code == 200
    assert client.post(INFER, json=oip_body(packed, {"steps": 1})).status_code == 200
    assert grpc_infer(service, packed, {"steps": 1}).outputs[0].name == "labels"


@pytest.mark.parametrize(
    "params,outputs,needle",
    [
        ({"steps": 0}, ["confidence"], "confidence needs at least one refiner step"),
        ({"steps": 1}, ["labels", ""], "blank name"),
        ({"steps": 1}, [" "], "blank name"),
    ],
)
def test_outputs_a_request_cannot_give_are_422_before_any_model_runs(client, packed, params, outputs, needle):
    before = batches_run(client)
    v1 = client.post(
        "/v1/complete", content=packed, params={**params, "outputs": ",".join(outputs)}, headers=OCTET_STREAM
    )
    assert needle in error_of(v1, 422)
    assert needle in error_of(client.post(INFER, json=oip_body(packed, params, outputs)), 422)
    assert batches_run(client) == before
