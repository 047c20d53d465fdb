"""Honest backpressure on a REAL uvicorn process (32 x 32 x 16 grid, tiny random-weight models, eager,
one request per batch):

- a 429's ``Retry-After`` is the predicted wait for the work ahead (the measured service time of the
  request's model and step count times the queue ahead), rounded up to whole seconds: the prediction
  its message states lies within a factor of 2 of the wait measured until that work has been
  answered; on a cold server (the step, conditioning and base times measured after warm-up, no
  request served yet) within a factor of 2 too (it was 2.4x the wait when it came from the warm-up's
  single timed run scaled by the step count);
- an OIP request of several frames that does not fit the queue is refused whole and holds no slot:
  single requests sent right after it are admitted;
- a request whose batch has started stops within a step once its deadline passes (504); one still
  queued at its deadline gets 504 and its work never runs.
"""

from __future__ import annotations

import math
import os
import re
import threading
import time

import httpx
import numpy as np
import pytest

from support_service import (
    OCTET_STREAM,
    REFINER_NAME,
    SMALL_GRID,
    error_of,
    metric_value,
    priced_seconds,
    sparse_occupancy,
)

pytestmark = [pytest.mark.slow, pytest.mark.serial]

STEPS = 8  # about 1.5-2.7 s a request on the shared 2-core CPU
QUEUE = 3


@pytest.fixture(scope="module")
def body() -> bytes:
    return np.packbits(sparse_occupancy(SMALL_GRID, seed=7)).tobytes()


def in_flight(service) -> float:
    return metric_value(httpx.get(f"{service.url}/metrics", timeout=10).text, "gssc_requests_in_flight")


def wait_in_flight(service, count: int) -> None:
    deadline = time.monotonic() + 60
    while in_flight(service) < count:
        assert time.monotonic() < deadline, f"{count} requests were never in flight together"
        time.sleep(0.02)


def send_in_background(url: str, body: bytes, count: int, answers: list) -> list[threading.Thread]:
    def one() -> None:
        answers.append(httpx.post(url, content=body, params={"steps": STEPS}, timeout=120, headers=OCTET_STREAM))

    threads = [threading.Thread(target=one) for _ in range(count)]
    for t in threads:
        t.start()
    return threads


@pytest.fixture(scope="module")
def service(start_service, tiny_repository_small_grid):
    return start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        max_batch_size=1,
        queue_size=QUEUE,
        warmup_runs=1,
        torch_threads=1,
        request_deadline_s=120,
    )


def _retry_after_and_wait_when_full(service, body, label: str, factor: float = 2.0) -> tuple[int, float]:
    """Fill ``service`` (one running, the queue full), send one more request: it must be refused with a
    Retry-After within ``factor`` of the time until the work ahead of it was answered (all 200)."""
    url = f"{service.url}/v1/complete"
    answers: list[httpx.Response] = []
    threads = send_in_background(url, body, 1 + QUEUE, answers)  # one running, the queue full
    wait_in_flight(service, 1 + QUEUE)
    refused_at = time.monotonic()
    refused = httpx.post(url, content=body, params={"steps": STEPS}, timeout=60, headers=OCTET_STREAM)
    message = error_of(refused, 429)
    assert "queue full" in message
    retry_after = int(refused.headers["retry-after"])
    found = re.search(r"should be done in about ([\d.]+) s", message)
    assert found, message
    predicted = float(found.group(1))  # the estimate itself, to 0.1 s; Retry-After rounds it up to whole seconds
    assert math.ceil(predicted - 0.05) <= retry_after <= max(1, math.ceil(predicted + 0.05)), (retry_after, message)
    for t in threads:
        t.join(120)
    waited = time.monotonic() - refused_at  # until the work ahead of it was answered
    print(f"{label}: Retry-After {retry_after} s (predicted {predicted:.1f} s), waited {waited:.2f} s")
    assert [r.status_code for r in answers] == [200] * (1 + QUEUE)
    assert predicted / factor <= waited <= factor * predicted, (predicted, waited)
    return retry_after, waited


def test_retry_after_is_within_a_factor_of_2_of_the_measured_wait(service, body):
    url = f"{service.url}/v1/complete"
    for _ in range(2):  # measure the service time of this model and step count
        assert (
            httpx.post(url, content=body, params={"steps": STEPS}, timeout=60, headers=OCTET_STREAM).status_code == 200
        )
    retry_after, waited = _retry_after_and_wait_when_full(service, body, "warm")
    assert retry_after >= 3  # 3 queued requests of > 1 s each ahead, plus the running one's remainder


def test_retry_after_on_a_cold_server_comes_from_the_warm_up(start_service, tiny_repository_small_grid, body):
    """No request served yet: the estimate is the compute budget's price (the base, conditioning and
    step times of the faster of two warm runs after warm-up, the steps times the request's), within a
    factor of 2 of the measured wait, as a warm server's (2.4 times the wait when it came from the
    warm-up's first run). Measured on the 2-core CPU, this module alone: predicted 3.1-3.6 s for waits
    of 4.1-4.9 s; 1.3-1.6 times the wait, rounded up, when the one-step warm runs priced every step
    with the conditioning their single step carries (2.1 times in a full CI run, and it failed)."""
    cold = start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        max_batch_size=1,
        queue_size=QUEUE,
        warmup_runs=2,
        torch_threads=1,
        request_deadline_s=120,
    )
    priced = [line for line in cold.log().splitlines() if "priced" in line]
    print("\n".join(priced))  # the step and base times the estimate came from, shown when it fails
    print("load average at ready: %.2f %.2f %.2f" % os.getloadavg())  # a neighbour's load inflates the price
    _retry_after_and_wait_when_full(cold, body, "cold", factor=2.0)


def test_a_refused_multi_frame_request_holds_no_queue_slot(service, body):
    url = f"{service.url}/v1/complete"
    answers: list[httpx.Response] = []
    threads = send_in_background(url, body, 2, answers)  # one running, one queued: 2 of 3 slots free
    wait_in_flight(service, 2)
    frames = np.frombuffer(body * QUEUE, dtype=np.uint8).reshape(QUEUE, -1)
    request = {
        "parameters": {"steps": 1},
        "inputs": [
            {"name": "occupancy", "datatype": "UINT8", "shape": list(frames.shape), "data": frames.reshape(-1).tolist()}
        ],
    }
    refused = httpx.post(f"{service.url}/v2/models/{REFINER_NAME}/infer", json=request, timeout=60)
    assert "queue full" in error_of(refused, 429) and int(refused.headers["retry-after"]) >= 1
    assert in_flight(service) == 2  # none of its 3 frames stayed queued
    threads += send_in_background(url, body, 2, answers)  # the 2 free slots are still free
    for t in threads:
        t.join(120)
    assert [r.status_code for r in answers] == [200] * 4, [(r.status_code, r.text[:200]) for r in answers]


def test_started_work_stops_within_a_step_once_its_deadline_passes(start_service, tiny_repository_small_grid, body):
    """A request whose batch started runs past its deadline no longer: the pipeline stops at its next
    step (504 naming how far it got), the worker is free, and one still queued at its deadline gets
    504 without running."""
    service = start_service(
        tiny_repository_small_grid,
        grid_shape=SMALL_GRID,
        max_batch_size=1,
        queue_size=4,
        warmup_runs=1,
        torch_threads=1,
        request_deadline_s=0.5,
    )
    url = f"{service.url}/v1/complete"
    answers: list[httpx.Response] = []
    sent = time.monotonic()
    threads = send_in_background(url, body, 1, answers)  # starts at once, would run > 1 s
    deadline = time.monotonic() + 30
    while metric_value(httpx.get(f"{service.url}/metrics", timeout=10).text, "gssc_batch_size_count") < 1:
        assert time.monotonic() < deadline, "the first request never started"
        time.sleep(0.01)
    queued = httpx.post(url, content=body, params={"steps": STEPS}, timeout=60, headers=OCTET_STREAM)  # waits behind it
    for t in threads:
        t.join(60)
    answered_s = time.monotonic() - sent
    (started,) = answers
    message = error_of(started, 504)
    assert "deadline of 0.5 s" in message and "its work stopped after" in message, message
    priced = priced_seconds(service.log())
    step_s, base_s = priced.step, priced.base
    first_s = priced.conditioning + step_s  # no stop check between a view's conditioning and its first step
    found = re.search(r"stopped after (\d+) correction steps(?: \(the last took ([\d.]+) s\))?", message)
    assert found, message
    done, last_s = int(found.group(1)), float(found.group(2) or 0.0)
    # the machine's pace while it ran: a neighbour's load slows the step under way (and the base) beside
    # the step time priced at start-up (1.43 s against a bound of 1.35 s at 0.28 s priced a step)
    pace = max(1.0, last_s / step_s)
    print(
        f"answered {answered_s:.2f} s after it was sent after {done} steps, the last {last_s:.2f} s; "
        f"priced: a step {step_s:.2f} s, a view's conditioning {priced.conditioning:.2f} s, the base {base_s:.2f} s"
    )
    # the deadline, plus the base or the step under way when it passed (and the answer's way back)
    assert answered_s < 0.5 + pace * (base_s + 1.5 * first_s) + 0.3, (answered_s, message)
    # far from running its STEPS steps: under half the request's price after the deadline
    assert done < STEPS and answered_s < 0.5 + 0.5 * pace * priced.request(STEPS) + 0.3
    # the queued request: skipped at its deadline, or (the worker was freed early) started and stopped
    queued_message = error_of(queued, 504)
    ran = "its work stopped after" in queued_message
    assert ran or "queued" in queued_message or "had not started" in queued_message, queued_message
    metrics = httpx.get(f"{service.url}/metrics", timeout=10).text
    assert metric_value(metrics, "gssc_batch_size_count") == 1 + ran
    assert metric_value(metrics, "gssc_work_cancelled_total", reason="deadline", stage="running") == 1 + ran
