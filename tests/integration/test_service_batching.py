"""The batcher on its own: grouping by key, limits, 429 / 504 / cancellation, exactly one answer per
accepted request, drain on close. The work function is a plain Python function recording its calls
(the batcher must not care what it runs); the pipeline behind it is tested through the app."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from service.batching import Batcher
from service.errors import ClientGone, DeadlineExceeded, NotReady, QueueFull


class Recorder:
    """run_batch that returns each payload doubled and records the batches it saw."""

    def __init__(self, delay_s: float = 0.0, gate: threading.Event | None = None):
        self.batches: list[tuple[object, list]] = []
        self.delay_s = delay_s
        self.gate = gate

    def __call__(self, key, payloads):
        if self.gate is not None:
            self.gate.wait(5)
        time.sleep(self.delay_s)
        self.batches.append((key, list(payloads)))
        return [2 * p for p in payloads]


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 20))


def test_requests_with_the_same_key_share_a_batch_up_to_the_maximum():
    async def main():
        rec = Recorder()
        batcher = Batcher(rec, max_batch_size=3, max_wait_s=0.2, queue_size=10)
        batcher.start()
        items = [batcher.submit("a", i, 5) for i in range(5)]
        results = await asyncio.gather(*(batcher.wait(it) for it in items))
        await batcher.close()
        return rec, results

    rec, results = run(main())
    assert results == [0, 2, 4, 6, 8]
    assert [len(p) for _, p in rec.batches] == [3, 2]
    assert [p for _, p in rec.batches] == [[0, 1, 2], [3, 4]]


def test_different_keys_never_share_a_batch():
    async def main():
        rec = Recorder()
        batcher = Batcher(rec, max_batch_size=4, max_wait_s=0.1, queue_size=10)
        batcher.start()
        items = [batcher.submit(k, i, 5) for i, k in enumerate("abab")]
        results = await asyncio.gather(*(batcher.wait(it) for it in items))
        await batcher.close()
        return rec, results

    rec, results = run(main())
    assert results == [0, 2, 4, 6]
    assert sorted((k, p) for k, p in rec.batches) == [("a", [0, 2]), ("b", [1, 3])]


def test_full_queue_answers_429_with_retry_after():
    async def main():
        gate = threading.Event()
        batcher = Batcher(Recorder(gate=gate), max_batch_size=1, max_wait_s=0.0, queue_size=2)
        batcher.start()
        first = batcher.submit("a", 0, 5)
        await asyncio.sleep(0.1)  # the worker takes the first item and blocks on the gate
        queued = [batcher.submit("a", i, 5) for i in (1, 2)]
        with pytest.raises(QueueFull) as excinfo:
            batcher.submit("a", 3, 5)
        gate.set()
        results = await asyncio.gather(*(batcher.wait(it) for it in [first, *queued]))
        await batcher.close()
        return excinfo.value, results

    err, results = run(main())
    assert err.status == 429 and int(err.headers["Retry-After"]) >= 1
    assert results == [0, 2, 4]


async def with_busy_worker(second_deadline_s: float, wait_second) -> Recorder:
    """Occupy the worker with payload 0 (held on a gate), queue payload 1, let ``wait_second(batcher,
    item)`` deal with it, release the gate; returns the recorder of the batches that actually ran."""
    gate = threading.Event()
    rec = Recorder(gate=gate)
    batcher = Batcher(rec, max_batch_size=1, max_wait_s=0.0, queue_size=4)
    batcher.start()
    blocker = batcher.submit("a", 0, 5)
    await asyncio.sleep(0.05)  # the worker takes payload 0 and blocks on the gate
    await wait_second(batcher, batcher.submit("a", 1, second_deadline_s))
    gate.set()
    assert await batcher.wait(blocker) == 0
    await batcher.close()
    return rec


def test_request_past_its_deadline_gets_504_and_its_work_is_skipped():
    async def expire(batcher, item):
        with pytest.raises(DeadlineExceeded):
            await batcher.wait(item)

    rec = run(with_busy_worker(0.2, expire))
    assert [p for _, p in rec.batches] == [[0]]  # the expired request never ran


def test_disconnected_client_is_cancelled_before_its_work_runs():
    async def disconnected() -> bool:
        return True

    async def leave(batcher, item):
        with pytest.raises(ClientGone):
            await batcher.wait(item, disconnected)

    rec = run(with_busy_worker(5, leave))
    assert [p for _, p in rec.batches] == [[0]]  # the abandoned request never ran


def test_close_drains_accepted_work_and_refuses_new_work():
    async def main():
        rec = Recorder(delay_s=0.05)
        batcher = Batcher(rec, max_batch_size=2, max_wait_s=0.0, queue_size=10)
        batcher.start()
        items = [batcher.submit("a", i, 5) for i in range(4)]
        await batcher.close(drain_timeout_s=5)
        with pytest.raises(NotReady):
            batcher.submit("a", 9, 5)
        return [it.future.result() for it in items]

    assert run(main()) == [0, 2, 4, 6]


def test_a_batch_returning_the_wrong_number_of_outputs_fails_every_request_once():
    def short(key, payloads):
        return payloads[:-1]

    async def main():
        batcher = Batcher(short, max_batch_size=2, max_wait_s=0.1, queue_size=4)
        batcher.start()
        items = [batcher.submit("a", i, 5) for i in range(2)]
        outcomes = await asyncio.gather(*(batcher.wait(it) for it in items), return_exceptions=True)
        await batcher.close()
        return outcomes

    outcomes = run(main())
    assert all(isinstance(o, RuntimeError) and "1 outputs for 2 inputs" in str(o) for o in outcomes)


def test_close_sheds_at_once_what_cannot_finish_and_abandons_a_batch_past_the_timeout():
    """Drain of 0.5 s with batches of 0.3 s (measured first): the queued batch that cannot end by the
    deadline gets 503 at once; the running batch, held past the timeout, is answered with a 503 at the
    timeout and left behind (``abandoned``): close() returns without waiting for its thread."""

    async def main():
        gate = threading.Event()
        rec = Recorder(delay_s=0.3)
        batcher = Batcher(rec, max_batch_size=1, max_wait_s=0.0, queue_size=8)
        batcher.start()
        assert await batcher.wait(batcher.submit("a", 0, 30)) == 0  # measures the service time of "a"
        rec.gate = gate
        running = batcher.submit("a", 1, 30)
        await asyncio.sleep(0.05)  # the worker takes it and blocks on the gate
        queued = [batcher.submit("a", i, 30) for i in (2, 3)]
        started = time.monotonic()
        closing = asyncio.create_task(batcher.close(drain_timeout_s=0.5))
        await asyncio.sleep(0.01)
        shed_at_once = [it.future.done() for it in queued]
        await closing
        closed_after = time.monotonic() - started
        abandoned = batcher.abandoned
        gate.set()  # the abandoned thread ends on its own; its result goes nowhere
        return (
            shed_at_once,
            running.future.exception(),
            [it.future.exception() for it in queued],
            closed_after,
            abandoned,
        )

    shed_at_once, running_error, errors, closed_after, abandoned = run(main())
    assert shed_at_once == [
        True,
        True,
    ]  # behind the running batch, each queued 0.3 s batch ends past the 0.5 s deadline
    assert all(isinstance(e, NotReady) and e.status == 503 and "drain timeout" in e.message for e in errors)
    assert (
        isinstance(running_error, NotReady) and "still running when its drain timeout passed" in running_error.message
    )
    assert abandoned and 0.45 <= closed_after < 2.0, closed_after


def test_close_lets_a_running_batch_that_fits_the_timeout_finish():
    async def main():
        rec = Recorder(delay_s=0.3)
        batcher = Batcher(rec, max_batch_size=1, max_wait_s=0.0, queue_size=8)
        batcher.start()
        running = batcher.submit("a", 4, 30)
        await asyncio.sleep(0.05)
        await batcher.close(drain_timeout_s=5)
        return running.future.result(), batcher.abandoned

    assert run(main()) == (8, False)


def test_a_request_of_several_frames_is_admitted_whole_or_not_at_all():
    async def main():
        gate = threading.Event()
        rec = Recorder(gate=gate)
        batcher = Batcher(rec, max_batch_size=1, max_wait_s=0.0, queue_size=3)
        batcher.start()
        blocker = batcher.submit("a", 0, 5)
        await asyncio.sleep(0.05)  # running: the queue is empty, 3 slots
        one = batcher.submit("a", 1, 5)
        with pytest.raises(QueueFull):
            batcher.submit_many("a", [10, 11, 12], 5)  # 3 frames, 2 slots left
        held = batcher.queued
        two = batcher.submit_many("a", [2, 3], 5)  # the refused request held nothing: both fit
        gate.set()
        results = await batcher.wait_all([blocker, one, *two])
        await batcher.close()
        return held, results, rec

    held, results, rec = run(main())
    assert held == 1
    assert results == [0, 2, 4, 6]
    assert sorted(p for _, (p,) in rec.batches) == [0, 1, 2, 3]  # no frame of the refused request ran


def test_started_work_is_answered_past_its_deadline_queued_work_is_not():
    async def main():
        rec = Recorder(delay_s=0.4)
        batcher = Batcher(rec, max_batch_size=1, max_wait_s=0.0, queue_size=4)
        batcher.start()
        started = batcher.submit("a", 1, 0.1)
        await asyncio.sleep(0.02)
        queued = batcher.submit("a", 2, 0.1)
        outcomes = await asyncio.gather(batcher.wait(started), batcher.wait(queued), return_exceptions=True)
        await batcher.close()
        return outcomes, rec

    (result, error), rec = run(main())
    assert result == 2  # 0.4 s of work against a 0.1 s deadline: it had started, so it is answered
    assert isinstance(error, DeadlineExceeded) and "had not started" in error.message
    assert [p for _, p in rec.batches] == [[1]]  # the queued one was skipped


def test_retry_after_is_the_predicted_wait_for_the_work_ahead():
    from service.inference import BatchKey

    async def main():
        gate = threading.Event()
        batcher = Batcher(Recorder(gate=gate), max_batch_size=2, max_wait_s=0.0, queue_size=4)
        batcher.start()
        key = BatchKey("m", "b", 3, "none")
        batcher.observe(key, 4.0)
        assert batcher.service_s(key._replace(steps=7)) == pytest.approx(8.0)  # (7 + 1) / (3 + 1) x 4 s
        assert batcher.service_s(key._replace(refiner="other")) == pytest.approx(4.0)  # another model: the mean
        running = batcher.submit(key, 0, 30)
        await asyncio.sleep(0.05)  # runs, ~4 s left
        queued = [batcher.submit(key, i, 30) for i in range(1, 5)]  # two batches of 2 behind it
        with pytest.raises(QueueFull) as excinfo:
            batcher.submit(key, 9, 30)
        gate.set()
        await batcher.wait_all([running, *queued])
        await batcher.close()
        return int(excinfo.value.headers["Retry-After"])

    assert run(main()) == 12  # ~3.95 s left of the running batch + 2 x 4 s, rounded up
