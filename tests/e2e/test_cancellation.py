"""Work stops when nobody waits for it, against a REAL ``gssc serve`` process (32 x 32 x 16 grid,
random-weight models, one request per batch, gRPC on): a budget-sized request (``tta=d4`` and the
most steps the compute budget admits, tens of seconds of work) whose client leaves while it runs
stops within one step and frees the worker; the next request starts at once. Over HTTP (the client
closes its connection), gRPC unary (the call is cancelled) and a gRPC stream item (the stream is
cancelled). Timed by events: the work is known to run when the batch counter moves, the next
request's queue time comes from its own ``Server-Timing``; nothing sleeps.

The metrics count each as cancelled: ``gssc_work_cancelled_total{reason="client_gone",
stage="running"}``, and the request by its status (HTTP 499, gRPC ``CANCELLED``).
"""

from __future__ import annotations

import re
import socket
import threading
import time

import grpc
import httpx
import numpy as np
import pytest

from support_service import (
    OCTET_STREAM,
    REFINER_NAME,
    SMALL_GRID,
    Priced,
    metric_value,
    priced_seconds,
    sparse_occupancy,
)

pytestmark = [pytest.mark.slow, pytest.mark.serial]
pb = pytest.importorskip("tritonclient.grpc.service_pb2", reason="tritonclient[grpc] is a test extra")
pb_grpc = pytest.importorskip("tritonclient.grpc.service_pb2_grpc")

BUDGET_S = 40.0
METHOD = "/inference.GRPCInferenceService/"


@pytest.fixture(scope="module")
def service(start_service, tiny_repository_small_grid):
    return start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        warmup_runs=1,  # the warm runs measure the step time the budget and this test reckon with
        torch_threads=1,
        max_batch_size=1,
        max_wait_ms=0,
        max_request_cost=BUDGET_S,
        grpc=True,
    )


@pytest.fixture(scope="module")
def priced(service) -> Priced:
    """The step, conditioning and base seconds the server measured after warm-up."""
    return priced_seconds(service.log())


@pytest.fixture(scope="module")
def budget_steps(priced) -> int:
    """Nearly the most steps of a tta=d4 request the budget admits (80 %: the prices move with each
    answered request), at least 4: tens of seconds here."""
    steps = min(100, int((0.8 * (BUDGET_S - priced.base) / 8 - priced.conditioning) / priced.step))
    assert steps >= 4, f"a step takes {priced.step:.2f} s: the budget of {BUDGET_S} s admits too little to test"
    return steps


@pytest.fixture(scope="module")
def packed() -> bytes:
    return np.packbits(sparse_occupancy(SMALL_GRID, seed=6).reshape(-1)).tobytes()


def metrics(service) -> str:
    return httpx.get(f"{service.url}/metrics", timeout=10).text


def cancelled_running(text: str) -> float:
    return metric_value(text, "gssc_work_cancelled_total", reason="client_gone", stage="running")


def assert_counted_cancelled(service, before: str, route: str, status: str, protocol: str) -> None:
    """The work counted as stopped while running, the request by its status, nothing left in flight."""
    after = metrics(service)
    assert cancelled_running(after) == cancelled_running(before) + 1
    labels = {"route": route, "model": REFINER_NAME, "status": status, "protocol": protocol}
    assert metric_value(after, "gssc_requests_total", **labels) == (
        metric_value(before, "gssc_requests_total", **labels) + 1
    )
    assert metric_value(after, "gssc_requests_in_flight") == 0


def wait_until_running(service, batches_before: float) -> None:
    """Until the big request's batch has started (the batch counter moved): an event, not a sleep."""
    deadline = time.monotonic() + 60
    while metric_value(metrics(service), "gssc_batch_size_count") < batches_before + 1:
        assert time.monotonic() < deadline, "the big request never started"
        time.sleep(0.01)  # a poll of the event, not a wait standing in for it


def next_request_started_after(service, packed: bytes, left_at: float) -> tuple[float, float]:
    """Send a small request now: (an upper bound on the seconds from ``left_at``, when the big
    request's client left, until the worker started this request: the time until its answer arrived
    less its own work after the queue (Server-Timing: base, bev, refiner, tta, encode); its queue time)."""
    response = httpx.post(
        f"{service.url}/v1/complete", content=packed, params={"steps": 1}, headers=OCTET_STREAM, timeout=120
    )
    answered = time.monotonic()
    assert response.status_code == 200, response.text[:300]
    stages = {k: float(v) / 1000 for k, v in re.findall(r"(\w+);dur=([\d.]+)", response.headers["server-timing"])}
    own_work = sum(stages.get(k, 0.0) for k in ("base", "bev", "refiner", "tta", "encode"))
    return answered - left_at - own_work, stages["queue"]


def assert_freed_within_a_step(started: tuple[float, float], priced: Priced, budget_steps: int) -> None:
    started_after, queue_s = started
    step_s = priced.conditioning + priced.step  # the longest span between two stop checks: a view's first step
    print(
        f"the next request started at most {started_after:.3f} s after the client left (queued {queue_s:.3f} s); "
        f"a view's first step takes {step_s:.3f} s, the big request {budget_steps} steps x 8 views"
    )
    # the step under way when the client left, the 50 ms disconnect poll, the small request's way in
    assert started_after < 1.5 * step_s + 0.5, (started_after, step_s)
    assert queue_s < 1.5 * step_s + 0.3, (queue_s, step_s)


def big_grpc_request(packed: bytes, steps: int) -> pb.ModelInferRequest:
    request = pb.ModelInferRequest(model_name=REFINER_NAME)
    request.inputs.add(name="occupancy", datatype="UINT8", shape=[1, len(packed)])
    request.raw_input_contents.append(packed)
    request.parameters["steps"].int64_param = steps
    request.parameters["tta"].string_param = "d4"
    return request


def test_http_client_leaving_frees_the_worker_within_a_step(service, priced, budget_steps, packed):
    before = metrics(service)
    query = f"steps={budget_steps}&tta=d4"
    head = (
        f"POST /v1/complete?{query} HTTP/1.1\r\nHost: 127.0.0.1:{service.port}\r\n"
        f"Content-Type: application/octet-stream\r\nContent-Length: {len(packed)}\r\n\r\n"
    ).encode()
    with socket.create_connection(("127.0.0.1", service.port), timeout=30) as sock:
        sock.sendall(head + packed)
        wait_until_running(service, metric_value(before, "gssc_batch_size_count"))
    left_at = time.monotonic()  # the connection is closed: the client is gone
    assert_freed_within_a_step(next_request_started_after(service, packed, left_at), priced, budget_steps)
    after = metrics(service)
    assert cancelled_running(after) == cancelled_running(before) + 1
    route = {"route": "/v1/complete", "model": REFINER_NAME, "status": "499", "protocol": "http"}
    assert (
        metric_value(after, "gssc_requests_total", **route) == metric_value(before, "gssc_requests_total", **route) + 1
    )
    assert metric_value(after, "gssc_requests_in_flight") == 0
    assert "Traceback" not in service.log()


def test_grpc_unary_cancel_frees_the_worker_within_a_step(service, priced, budget_steps, packed):
    before = metrics(service)
    with grpc.insecure_channel(f"127.0.0.1:{service.settings['grpc_port']}") as channel:
        call = pb_grpc.GRPCInferenceServiceStub(channel).ModelInfer.future(
            big_grpc_request(packed, budget_steps), timeout=300
        )
        wait_until_running(service, metric_value(before, "gssc_batch_size_count"))
        call.cancel()
        left_at = time.monotonic()
        started = next_request_started_after(service, packed, left_at)
    assert_freed_within_a_step(started, priced, budget_steps)
    assert_counted_cancelled(service, before, METHOD + "ModelInfer", "CANCELLED", "grpc")


def test_grpc_stream_cancel_frees_the_worker_within_a_step(service, priced, budget_steps, packed):
    before = metrics(service)
    hold = threading.Event()

    def one_then_hold():
        yield big_grpc_request(packed, budget_steps)
        hold.wait(120)

    with grpc.insecure_channel(f"127.0.0.1:{service.settings['grpc_port']}") as channel:
        call = pb_grpc.GRPCInferenceServiceStub(channel).ModelStreamInfer(one_then_hold(), timeout=300)
        wait_until_running(service, metric_value(before, "gssc_batch_size_count"))
        call.cancel()
        left_at = time.monotonic()
        started = next_request_started_after(service, packed, left_at)
    hold.set()
    assert_freed_within_a_step(started, priced, budget_steps)
    assert_counted_cancelled(service, before, METHOD + "ModelStreamInfer", "CANCELLED", "grpc")
