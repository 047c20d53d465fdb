"""The drain keeps its promise, on a REAL ``gssc serve`` process (32 x 32 x 16 grid, tiny random-weight
models, eager): SIGTERM with a drain timeout shorter than the work in flight. Readiness is 503 at
once, a new request gets a JSON 503 with ``Retry-After``, every request in flight ends with 200 (the
running batch, and queued work that fits the drain) or a JSON 503 (queued work that does not), no
plain 500 and no traceback anywhere, and the process exits 0 within the drain timeout + 2 s."""

from __future__ import annotations

import signal
import threading
import time

import httpx
import numpy as np
import pytest

from support_service import SMALL_GRID, error_of, metric_value, sparse_occupancy

pytestmark = pytest.mark.slow

DRAIN_S = 5.0
IN_FLIGHT = 6
STEPS = 8  # about 1.5-2.7 s a request on the shared 2-core CPU: 6 of them are 2-3x the drain timeout


@pytest.fixture(scope="module")
def body() -> bytes:
    return np.packbits(sparse_occupancy(SMALL_GRID, seed=5)).tobytes()


def test_sigterm_drains_within_the_timeout_and_exits_0(start_service, tiny_repository_small_grid, body):
    service = start_service(tiny_repository_small_grid, grid_shape=SMALL_GRID, max_batch_size=1, queue_size=8,
                            warmup_runs=1, torch_threads=1, drain_timeout_s=DRAIN_S, request_deadline_s=120)
    url = f"{service.url}/v1/complete"
    calibrate = time.monotonic()  # one request measures the service time of this key (the drain plans with it)
    assert httpx.post(url, content=body, params={"steps": STEPS}, timeout=60).status_code == 200
    one_s = time.monotonic() - calibrate
    answers: list[httpx.Response] = []
    lock = threading.Lock()

    def one() -> None:
        response = httpx.post(url, content=body, params={"steps": STEPS}, timeout=120)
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
    refused = httpx.post(url, content=body, params={"steps": 1}, timeout=10)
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
    assert log.count('"POST /v1/complete?steps=8 HTTP/1.1" 200') == 1 + statuses.count(200)


def test_uvicorn_graceful_timeout_exceeds_the_drain_timeout():
    from service.server import SHUTDOWN_MARGIN_S, graceful_timeout_s
    from service.settings import ServiceSettings

    for drain in (0.0, 2.5, 30.0):
        settings = ServiceSettings(drain_timeout_s=drain)
        assert graceful_timeout_s(settings) >= drain + SHUTDOWN_MARGIN_S > drain


def test_sigterm_while_idle_exits_0_at_once(start_service, tiny_repository_small_grid):
    service = start_service(tiny_repository_small_grid, grid_shape=SMALL_GRID, warmup_runs=0, torch_threads=1,
                            drain_timeout_s=30)
    started = time.monotonic()
    assert service.stop(timeout_s=30) == 0
    assert time.monotonic() - started < 10  # nothing to drain: no wait for the 30 s timeout
    assert "Finished server process" in service.log()
