"""Bounded load on a real uvicorn process (loopback, 32 x 32 x 16 grid, tiny random-weight models):
every request ends in 200 or an explicit 429 / 503 / 504, the counts add up to the requests sent,
and the /metrics request counters agree with what the clients saw. Then a graceful shutdown drains
the requests it had accepted."""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import threading
import time

import httpx
import numpy as np
import pytest

from support_service import OCTET_STREAM, REFINER_NAME, SMALL_GRID, metric_value, sparse_occupancy

pytestmark = [pytest.mark.slow, pytest.mark.serial]
logger = logging.getLogger(__name__)

REQUESTS = 40  # hard cap on requests sent
CONCURRENCY = 10  # clients in flight at once
MAX_DURATION_S = 90  # hard cap on the whole load phase
ALLOWED = {200, 429, 503, 504}


@pytest.fixture(scope="module")
def body() -> bytes:
    return np.packbits(sparse_occupancy(SMALL_GRID, seed=11)).tobytes()


def test_bounded_concurrent_load_ends_every_request_explicitly(start_service, tiny_repository_small_grid, body):
    service = start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        max_batch_size=2,
        max_wait_ms=10,
        queue_size=3,
        request_deadline_s=30.0,
        warmup_runs=1,
        torch_threads=1,
    )
    started = time.monotonic()
    statuses: list[int] = []
    lock = threading.Lock()

    def one(i: int) -> None:
        with httpx.Client(timeout=30) as client:
            if time.monotonic() - started > MAX_DURATION_S:
                return
            response = client.post(
                f"{service.url}/v1/complete", content=body, params={"steps": 1 + i % 3}, headers=OCTET_STREAM
            )
            if response.status_code == 429:
                assert int(response.headers["retry-after"]) >= 1
            if response.status_code != 200:
                assert response.json()["error"]
            with lock:
                statuses.append(response.status_code)

    with concurrent.futures.ThreadPoolExecutor(CONCURRENCY) as pool:
        for future in [pool.submit(one, i) for i in range(REQUESTS)]:
            future.result()
    elapsed = time.monotonic() - started
    counts = collections.Counter(statuses)
    logger.info("load: %d requests in %.1f s, statuses %s", len(statuses), elapsed, dict(counts))
    assert len(statuses) == REQUESTS, (counts, elapsed)
    assert set(counts) <= ALLOWED, counts
    assert counts[200] >= 1 and sum(counts.values()) == REQUESTS
    assert counts[429] >= 1, counts  # 10 concurrent clients against a queue of 3 must overflow it

    metrics = httpx.get(f"{service.url}/metrics", timeout=30).text
    for status in ALLOWED:
        counted = metric_value(
            metrics, "gssc_requests_total", route="/v1/complete", model=REFINER_NAME, status=str(status)
        )
        assert counted == counts[status], (status, counted, counts)
    assert metric_value(metrics, "gssc_requests_in_flight") == 0
    answered = metric_value(metrics, "gssc_stage_latency_seconds_count", stage="total")
    assert answered == counts[200]
    assert metric_value(metrics, "gssc_batch_size_count") >= 1
    assert 'HTTP/1.1" 500' not in service.log()


def test_graceful_shutdown_drains_accepted_requests(start_service, tiny_repository_small_grid, body):
    service = start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        max_batch_size=1,
        queue_size=8,
        warmup_runs=0,
        torch_threads=1,
        drain_timeout_s=60,
    )
    results: list[int] = []

    def one() -> None:
        response = httpx.post(
            f"{service.url}/v1/complete", content=body, params={"steps": 6}, timeout=120, headers=OCTET_STREAM
        )
        results.append(response.status_code)

    threads = [threading.Thread(target=one) for _ in range(3)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # wait until the server has accepted all three
        if metric_value(httpx.get(f"{service.url}/metrics", timeout=10).text, "gssc_requests_in_flight") == 3:
            break
        time.sleep(0.02)
    else:
        pytest.fail("the three requests were never in flight together")
    code = service.stop(timeout_s=120)
    for t in threads:
        t.join(120)
    assert results == [200, 200, 200]
    assert code == 0  # a drained shutdown is a normal end (service.server)
    log = service.log()
    assert log.index("signal SIGTERM: draining") < log.rindex('"POST /v1/complete?steps=6 HTTP/1.1" 200')
    assert "Application shutdown complete" in log


def test_disconnected_client_work_is_cancelled(start_service, tiny_repository_small_grid, body):
    service = start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        max_batch_size=1,
        queue_size=8,
        warmup_runs=0,
        torch_threads=1,
    )
    results: list[int] = []

    def slow() -> None:
        response = httpx.post(
            f"{service.url}/v1/complete", content=body, params={"steps": 8}, timeout=120, headers=OCTET_STREAM
        )
        results.append(response.status_code)

    blocker = threading.Thread(target=slow)
    blocker.start()
    deadline = time.monotonic() + 60
    while metric_value(httpx.get(f"{service.url}/metrics", timeout=10).text, "gssc_batch_size_count") < 1:
        assert time.monotonic() < deadline, "the first request never started"
        time.sleep(0.02)
    # a second request queues behind the running one; its client gives up and closes the connection
    with pytest.raises(httpx.ReadTimeout):
        httpx.post(f"{service.url}/v1/complete", content=body, params={"steps": 1}, timeout=0.5, headers=OCTET_STREAM)
    blocker.join(120)
    assert results == [200]
    deadline = time.monotonic() + 30
    while True:
        metrics = httpx.get(f"{service.url}/metrics", timeout=10).text
        gone = metric_value(metrics, "gssc_requests_total", route="/v1/complete", model=REFINER_NAME, status="499")
        if gone == 1 or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert gone == 1  # the abandoned request ended exactly once, as cancelled
    time.sleep(0.5)  # give the worker the chance to (wrongly) run it
    metrics = httpx.get(f"{service.url}/metrics", timeout=10).text
    assert metric_value(metrics, "gssc_batch_size_count") == 1  # only the first request's batch ever ran
    assert metric_value(metrics, "gssc_requests_in_flight") == 0
