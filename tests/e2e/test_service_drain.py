"""The drain keeps its promise, on a REAL ``gssc serve`` process (32 x 32 x 16 grid, tiny random-weight
models, eager): SIGTERM with a drain timeout shorter than the work in flight. Readiness is 503 at
once, a new request gets a JSON 503 with ``Retry-After``, every request in flight ends with 200 (the
running batch, and queued work that fits the drain) or a JSON 503 (queued work that does not), no
plain 500 and no traceback anywhere, and the process exits 0 within the drain timeout + 2 s. The same
bound holds when the one running batch is longer than the whole drain timeout (its request gets a
JSON 503 at the timeout), when a body is still uploading (503 at once, no wait for the body read
timeout) and when the service is stopped during a long warm-up."""

from __future__ import annotations

import signal
import threading
import time

import httpx
import numpy as np
import pytest

from support_service import OCTET_STREAM, SMALL_GRID, error_of, metric_value, sparse_occupancy

pytestmark = [pytest.mark.slow, pytest.mark.serial]

DRAIN_S = 5.0
IN_FLIGHT = 6
STEPS = 8  # at least; about 1.5-2.7 s a request on a busy 2-core CPU, 0.75 s on a fast idle one


def calibrated_steps(url: str, body: bytes) -> tuple[int, float]:
    """Steps for a request of about a third of the drain timeout on this machine (at least STEPS), so
    the running request ends inside the drain and IN_FLIGHT of them outlast it; and the seconds one
    such request took (that request also gives the drain its service time estimate for the key)."""
    start = time.monotonic()
    assert httpx.post(url, content=body, params={"steps": STEPS}, timeout=60, headers=OCTET_STREAM).status_code == 200
    steps = min(100, max(STEPS, round(STEPS * (DRAIN_S / 3) / (time.monotonic() - start))))
    start = time.monotonic()
    assert httpx.post(url, content=body, params={"steps": steps}, timeout=120, headers=OCTET_STREAM).status_code == 200
    return steps, time.monotonic() - start


@pytest.fixture(scope="module")
def body() -> bytes:
    return np.packbits(sparse_occupancy(SMALL_GRID, seed=5)).tobytes()


def test_sigterm_drains_within_the_timeout_and_exits_0(start_service, tiny_repository_small_grid, body):
    service = start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        max_batch_size=1,
        queue_size=8,
        warmup_runs=1,
        torch_threads=1,
        drain_timeout_s=DRAIN_S,
        request_deadline_s=120,
    )
    url = f"{service.url}/v1/complete"
    steps, one_s = calibrated_steps(url, body)  # the drain plans with the service time of this key
    answers: list[httpx.Response] = []
    lock = threading.Lock()

    def one() -> None:
        response = httpx.post(url, content=body, params={"steps": steps}, timeout=120, headers=OCTET_STREAM)
        with lock:
            answers.append(response)

    threads = [threading.Thread(target=one) for _ in range(IN_FLIGHT)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 60
    while metric_value(httpx.get(f"{service.url}/metrics", timeout=10).text, "gssc_requests_in_flight") < IN_FLIGHT:
        assert time.monotonic() < deadline, "the requests were never in flight together"
        time.sleep(0.02)
    assert IN_FLIGHT * one_s > DRAIN_S  # the work in flight is longer than the drain timeout

    sigterm_at = time.monotonic()
    service.process.send_signal(signal.SIGTERM)
    ready = httpx.get(f"{service.url}/v2/health/ready", timeout=5)
    assert "shutting down" in error_of(ready, 503)
    refused = httpx.post(url, content=body, params={"steps": 1}, timeout=10, headers=OCTET_STREAM)
    assert "shutting down" in error_of(refused, 503) and int(refused.headers["retry-after"]) >= 1

    code = service.process.wait(DRAIN_S + 10)
    elapsed = time.monotonic() - sigterm_at
    for t in threads:
        t.join(30)
    log = service.log()
    statuses = sorted(r.status_code for r in answers)
    assert len(answers) == IN_FLIGHT, (statuses, log[-3000:])
    for response in answers:
        if response.status_code != 200:
            assert "drain timeout" in error_of(response, 503) and int(response.headers["retry-after"]) >= 1
    assert statuses.count(200) >= 1 and statuses.count(503) >= 1, statuses  # the running batch finished
    assert code == 0, log[-3000:]
    assert elapsed <= DRAIN_S + 2.0, (elapsed, statuses, log[-3000:])
    assert "Traceback" not in log and 'HTTP/1.1" 500' not in log and "Cancel" not in log, log[-3000:]
    assert log.index("draining for up to 5.0 s") < log.index("Shutting down")  # the drain ran before uvicorn's
    # the 200s left after SIGTERM: the drain answered them
    calibration = 1 + (steps == STEPS)  # the calibrating requests of this many steps
    assert log.count(f'"POST /v1/complete?steps={steps} HTTP/1.1" 200') == calibration + statuses.count(200)


def test_uvicorn_graceful_timeout_exceeds_the_drain_timeout():
    from service.server import SHUTDOWN_MARGIN_S, graceful_timeout_s
    from service.settings import ServiceSettings

    for drain in (0.0, 2.5, 30.0):
        settings = ServiceSettings(drain_timeout_s=drain)
        assert graceful_timeout_s(settings) >= drain + SHUTDOWN_MARGIN_S > drain


def test_sigterm_while_idle_exits_0_at_once(start_service, tiny_repository_small_grid):
    service = start_service(
        tiny_repository_small_grid, grid_shape=SMALL_GRID, warmup_runs=0, torch_threads=1, drain_timeout_s=30
    )
    started = time.monotonic()
    assert service.stop(timeout_s=30) == 0
    assert time.monotonic() - started < 10  # nothing to drain: no wait for the 30 s timeout
    assert "Finished server process" in service.log()


def wait_in_flight(service, count: int) -> None:
    deadline = time.monotonic() + 60
    while metric_value(httpx.get(f"{service.url}/metrics", timeout=10).text, "gssc_requests_in_flight") < count:
        assert time.monotonic() < deadline, "the requests were never in flight"
        time.sleep(0.02)


def assert_clean_exit(service, sigterm_at: float, drain_s: float) -> str:
    code = service.process.wait(drain_s + 20)
    elapsed = time.monotonic() - sigterm_at
    log = service.log()
    assert code == 0, log[-3000:]
    assert elapsed <= drain_s + 2.0, (elapsed, log[-3000:])
    assert "Traceback" not in log and 'HTTP/1.1" 500' not in log, log[-3000:]
    return log


def test_a_batch_longer_than_the_drain_timeout_gets_503_and_the_exit_keeps_the_timeout(
    start_service, tiny_repository_small_grid, body
):
    """The running batch alone outlasts the drain: at the timeout its request gets a JSON 503 naming
    that, its work stops at the next step, and the process exits 0 within the timeout (without waiting
    for a forward pass still under way: it would be killed at the orchestrator's grace period anyway)."""
    drain_s = 2.0
    service = start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        max_batch_size=1,
        warmup_runs=1,
        torch_threads=1,
        drain_timeout_s=drain_s,
        request_deadline_s=300,
    )
    url = f"{service.url}/v1/complete"
    calibrate = time.monotonic()
    assert httpx.post(url, content=body, params={"steps": 4}, timeout=60, headers=OCTET_STREAM).status_code == 200
    long_steps = min(100, max(40, int(4 * 4 * drain_s / max(time.monotonic() - calibrate, 0.05))))
    answers: list[httpx.Response] = []
    thread = threading.Thread(
        target=lambda: answers.append(
            httpx.post(url, content=body, params={"steps": long_steps}, timeout=300, headers=OCTET_STREAM)
        )
    )
    thread.start()
    wait_in_flight(service, 1)
    time.sleep(0.3)  # the batch has started (max_wait_s is far shorter)
    sigterm_at = time.monotonic()
    service.process.send_signal(signal.SIGTERM)
    log = assert_clean_exit(service, sigterm_at, drain_s)
    thread.join(30)
    assert len(answers) == 1
    assert "still running when its drain timeout passed" in error_of(answers[0], 503)
    assert int(answers[0].headers["retry-after"]) >= 1
    # its request was answered and marked cancelled: the pipeline stops at its next step, so the exit
    # seldom finds the thread still in a forward pass (when it does, it does not wait for it)
    assert "outlasts the drain timeout" in log, log[-3000:]


def test_a_body_still_uploading_at_sigterm_gets_503_at_once(start_service, tiny_repository_small_grid, body):
    """A client that sent half a body when the drain begins: not accepted work yet, so a JSON 503 at
    once; the shutdown does not wait for the body read timeout (60 s here)."""
    import socket

    drain_s = 3.0
    service = start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        warmup_runs=0,
        torch_threads=1,
        drain_timeout_s=drain_s,
        body_read_timeout_s=60,
    )
    with socket.create_connection(("127.0.0.1", service.port), timeout=10) as sock:
        sock.sendall(
            (
                f"POST /v1/complete HTTP/1.1\r\nHost: 127.0.0.1:{service.port}\r\n"
                f"Content-Type: application/octet-stream\r\nContent-Length: {len(body)}\r\n\r\n"
            ).encode()
            + body[: len(body) // 2]
        )
        time.sleep(0.5)  # the route is reading the body (gssc_requests_in_flight counts accepted work only)
        sigterm_at = time.monotonic()
        service.process.send_signal(signal.SIGTERM)
        sock.settimeout(drain_s + 10)
        answer = b""
        while chunk := sock.recv(65536):
            answer += chunk
            if b"\r\n\r\n" in answer and answer.rstrip().endswith(b"}"):
                break
        answered_s = time.monotonic() - sigterm_at
    assert answer.startswith(b"HTTP/1.1 503"), answer[:300]
    assert b"retry-after" in answer.lower() and b"still uploading" in answer, answer[:500]
    assert answered_s < 2.0, answered_s
    assert_clean_exit(service, sigterm_at, drain_s)


def test_sigterm_during_a_long_warm_up_exits_0_within_the_drain_timeout(start_service, tiny_repository_small_grid):
    """The warm-up runs in a thread of its own (not asyncio's default executor, which asyncio.run
    would join): a pod stopped while it still warms up exits 0 without waiting for it."""
    drain_s = 2.0
    service = start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        warmup_runs=400,
        torch_threads=1,
        drain_timeout_s=drain_s,
        wait_ready=False,
    )
    deadline = time.monotonic() + 120
    while "loaded refiner" not in service.log():
        assert time.monotonic() < deadline and service.process.poll() is None, service.log()[-3000:]
        time.sleep(0.1)
    time.sleep(1.0)
    assert httpx.get(f"{service.url}/v2/health/ready", timeout=5).status_code == 503
    sigterm_at = time.monotonic()
    service.process.send_signal(signal.SIGTERM)
    assert_clean_exit(service, sigterm_at, drain_s)
