"""Dynamic batching: a bounded queue in front of one worker thread that runs the pipeline.

Requests with the same batch key (model, base, steps, TTA, outputs) are grouped, up to
``max_batch_size``, waiting at most ``max_wait_s`` after the oldest one arrived. Rules:

- a full queue refuses new work at once with 429 and ``Retry-After`` (:class:`QueueFull`): the
  predicted wait for the work ahead (the running batch's remaining time plus the queued batches),
  from the measured service time, a moving average per batch key (model, base, steps, TTA);
- a request of several frames is admitted atomically (:meth:`Batcher.submit_many`): all its frames
  or none, so a refused request holds no queue slot;
- a closing batcher refuses new work with 503 (:class:`NotReady`);
- a request whose work has not started by its deadline gets 504 (:class:`DeadlineExceeded`) and its
  work is skipped;
- a request whose client disconnected is cancelled: skipped if still queued;
- with ``cancellable`` (the service's pipeline), a running batch is asked between two correction
  steps whether anyone still waits for it: once every request of the batch is cancelled or past its
  deadline, the pipeline stops there (within one step; :class:`service.errors.WorkStopped`), each
  request gets 499 (:class:`ClientGone`) or 504 and the worker takes the next batch at once; without
  it, started work runs to its end (its result dropped if nobody waits);
- shutdown (:meth:`Batcher.close`) stops intake and drains within the drain timeout: queued work
  predicted not to finish by then gets 503 at once (and again before each batch starts), work still
  queued at the timeout gets 503, a running batch finishes if it can by the timeout; one still
  running then (it was longer than the whole drain timeout) is abandoned: its requests get a JSON 503
  at the timeout and :attr:`Batcher.abandoned` tells the server to exit without waiting for the thread
  (a forward pass cannot be interrupted, and an orchestrator would kill the process at its grace
  period anyway);
- every accepted request's future is resolved exactly once (result or error), and the number of
  outputs of a batch is checked against the number of inputs.

:class:`ComputeBudget` prices a request before it is queued (seconds of the worker it would take:
the base, plus for each TTA view the refiner's conditioning and steps x its step time, measured at
warm-up and then averaged over the served requests) and refuses one over the limit with 422; its
prices are also the batcher's service-time estimate for a batch key it has not measured yet
(``Retry-After`` on a cold server).
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import functools
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Awaitable, Callable, Hashable, Sequence

from service.errors import (
    ClientGone,
    DeadlineExceeded,
    NotReady,
    QueueFull,
    ServiceError,
    UnprocessableInput,
    WorkStopped,
)

logger = logging.getLogger(__name__)

RunBatch = Callable[[Hashable, Sequence[Any]], Sequence[Any]]
DRAIN_SAFETY = 1.5
"""While draining, a batch starts only if 1.5 x its predicted duration ends before the drain deadline:
a batch cannot be interrupted, and one that overran would push the exit past the drain timeout."""


COST_SETTING = "GSSC_MAX_REQUEST_COST"
_SMOOTHING = 0.3  # weight of the newest measurement in the moving averages


class ComputeBudget:
    """Prices requests in seconds of the pipeline worker: ``base_s[base] + views x (cond_s[refiner] +
    steps x step_s[refiner])``. ``step_s`` is one correction step of one view (the denoiser forward and
    the scheduler's update), ``cond_s`` preparing what one view's steps share (its one-hot inputs, the
    LiDAR encoder and the BEV embedding, once a view whatever its step count), ``base_s`` one base
    forward; all are first measured at warm-up (:meth:`observe` on a warm run's timings), then moving
    averages of the requests served. A model not measured yet cannot be priced (:meth:`price` returns
    None) and its requests are admitted."""

    def __init__(self, max_cost_s: float):
        self.max_cost_s = max_cost_s
        self.step_s: dict[str, float] = {}
        self.cond_s: dict[str, float] = {}
        self.base_s: dict[str, float] = {}

    def observe(self, refiner: str, base: str | None, timings: dict) -> None:
        """Fold one pipeline output's ``timings`` into the averages: ``refiner_steps`` (seconds of each
        correction step), ``refiner_conditioning`` (seconds of each view's conditioning), ``base``;
        ``base`` None: the base did not run (a client's own base prediction)."""
        steps = _seconds(timings.get("refiner_steps"))
        if steps:
            _fold(self.step_s, refiner, sum(steps) / len(steps))
        conditioning = _seconds(timings.get("refiner_conditioning"))
        if conditioning:
            _fold(self.cond_s, refiner, sum(conditioning) / len(conditioning))
        if base is not None and isinstance(timings.get("base"), (int, float)):
            _fold(self.base_s, base, float(timings["base"]))

    def price(self, refiner: str, base: str | None, steps: int, views: int) -> float | None:
        """Predicted seconds of one request alone (None: a model it needs is not measured yet)."""
        base_s = 0.0 if base is None else self.base_s.get(base)
        if base_s is None or not steps:
            return base_s
        step_s = self.step_s.get(refiner)
        if step_s is None:
            return None
        return base_s + views * (self.cond_s.get(refiner, 0.0) + steps * step_s)

    def check(self, refiner: str, base: str | None, steps: int, views: int, tta: str) -> None:
        """422 naming the limit when the request's price exceeds it."""
        cost = self.price(refiner, base, steps, views)
        if cost is not None and cost > self.max_cost_s:
            step_ms = 1000.0 * self.step_s.get(refiner, 0.0)
            cond_ms = 1000.0 * self.cond_s.get(refiner, 0.0)
            raise UnprocessableInput(
                f"steps={steps}, tta={tta} is priced at {cost:.1f} s of compute ({views} views x ({cond_ms:.1f} ms "
                f"of conditioning + {steps} steps x {step_ms:.1f} ms a step) of {refiner}, plus the base), over "
                f"the limit of {self.max_cost_s:g} s a request ({COST_SETTING}); ask for fewer steps or views"
            )


def _seconds(values) -> list[float]:
    return [float(v) for v in values or [] if isinstance(v, (int, float))]


def _fold(averages: dict, key: str, seconds: float) -> None:
    known = averages.get(key)
    averages[key] = seconds if known is None else (1 - _SMOOTHING) * known + _SMOOTHING * seconds


@dataclass(eq=False)  # identity: items are compared by ``in`` (their payloads are arrays)
class WorkItem:
    """One accepted request. Times are ``time.monotonic()`` seconds."""

    key: Hashable
    payload: Any
    future: asyncio.Future
    enqueued_at: float
    deadline: float
    cancelled: bool = False
    started_at: float | None = None
    batch_size: int = 0
    meta: dict = field(default_factory=dict)

    @property
    def queue_s(self) -> float:
        return (self.started_at or time.monotonic()) - self.enqueued_at


class Batcher:
    """Groups work items and runs ``run_batch(key, payloads) -> results`` in one worker thread."""

    def __init__(
        self,
        run_batch: RunBatch,
        *,
        max_batch_size: int,
        max_wait_s: float,
        queue_size: int,
        on_batch: Callable[[int], None] | None = None,
        estimate: Callable[[Hashable], float | None] | None = None,
        cancellable: bool = False,
        on_cancelled: Callable[[str, str], None] | None = None,
        on_executed: Callable[[Hashable, int, float], None] | None = None,
    ):
        if max_batch_size < 1 or queue_size < 1 or max_wait_s < 0:
            raise ValueError("max_batch_size and queue_size must be >= 1 and max_wait_s >= 0")
        self._run_batch = run_batch
        self.max_batch_size = max_batch_size
        self.max_wait_s = max_wait_s
        self.queue_size = queue_size
        self._on_batch = on_batch
        self._estimate = estimate  # a key's predicted batch duration before one was measured (ComputeBudget)
        # run_batch(key, payloads, cancelled) takes a stop check (see the module docstring)
        self._cancellable = cancellable
        self._on_cancelled = on_cancelled or (lambda reason, stage: None)  # (client_gone | deadline, queued | running)
        self._on_executed = on_executed  # (key, batch size, seconds) of every batch that ran to its results
        self._pending: collections.deque[WorkItem] = collections.deque()
        self._wakeup: asyncio.Event | None = None
        self._worker: asyncio.Task | None = None
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="gssc-pipeline")
        self._closing = False
        self._drain_deadline = math.inf
        self._running: tuple[Hashable, float] | None = None  # (key, start) of the batch in the executor
        self._running_items: list[WorkItem] = []  # that batch's requests
        self.abandoned = False  # a batch was still running at the drain timeout: its thread is left behind
        self._service_s: dict[Hashable, float] = {}  # moving average of one batch's duration per key

    # --- lifecycle
    def start(self) -> None:
        if self._worker is None:
            self._wakeup = asyncio.Event()
            self._worker = asyncio.get_running_loop().create_task(self._work(), name="gssc-batcher")

    async def close(self, drain_timeout_s: float = 30.0) -> None:
        """Stop intake and drain: queued work predicted not to finish within ``drain_timeout_s``
        gets 503 at once, the rest runs; work still queued at the timeout gets 503; a batch still
        running at the timeout is abandoned (its requests get 503, :attr:`abandoned` is set; a forward
        pass cannot be interrupted, so the caller exits without joining the pipeline thread). Idempotent."""
        if not self._closing:
            self._closing = True
            self._drain_deadline = time.monotonic() + drain_timeout_s
            shed = self._shed_unfinishable()
            if shed:
                logger.info(
                    "drain: %d queued requests cannot finish within %.1f s; they get 503", shed, drain_timeout_s
                )
        if self._wakeup is not None:
            self._wakeup.set()
        if self._worker is not None and not self._worker.done():
            try:
                await asyncio.wait_for(asyncio.shield(self._worker), max(0.0, self._drain_deadline - time.monotonic()))
            except asyncio.TimeoutError:
                logger.warning(
                    "drain timed out after %.1f s; %d queued requests get 503", drain_timeout_s, len(self._pending)
                )
        while self._pending:
            self._resolve_error(self._pending.popleft(), self._draining_error())
        if self._worker is not None and not self._worker.done():
            if self._running is not None:  # past the drain deadline: answer its requests, leave the thread
                key, started = self._running
                logger.warning(
                    "drain: the running batch of %d (%.1f s so far) outlasts the drain timeout; its "
                    "requests get 503 and the pipeline thread is abandoned",
                    len(self._running_items),
                    time.monotonic() - started,
                )
                for item in self._running_items:
                    item.cancelled = True  # the pipeline stops at its next step: the thread ends soon
                    self._resolve_error(
                        item,
                        NotReady(
                            "the service is shutting down: this request was still running when its drain timeout "
                            "passed; retry (another replica)"
                        ),
                    )
                self.abandoned = True
                self._worker.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await self._worker
            else:  # between batches: nothing is left to run, the worker returns at once
                await asyncio.shield(self._worker)
        self._executor.shutdown(wait=False, cancel_futures=True)

    @property
    def closing(self) -> bool:
        return self._closing

    @property
    def queued(self) -> int:
        return len(self._pending)

    # --- service time
    def observe(self, key: Hashable, seconds: float) -> None:
        """Fold one batch's measured duration into the moving average of its key."""
        known = self._service_s.get(key)
        self._service_s[key] = seconds if known is None else 0.7 * known + 0.3 * seconds

    def service_s(self, key: Hashable) -> float:
        """The expected duration of one batch of ``key``: its moving average. For a key never seen:
        the ``estimate`` (the compute budget's price, from the measured step and base times) when it
        has one; else a key with a step count (``BatchKey``) scales the nearest measured step count of
        the same model, base and TTA by (steps + 1) / (measured steps + 1) (the base costs about a
        step); otherwise the mean over the keys measured so far (1 s before any measurement)."""
        known = self._service_s.get(key)
        if known is not None:
            return known
        estimated = self._estimate(key) if self._estimate is not None else None
        if estimated is not None:
            return estimated
        steps = getattr(key, "steps", None)
        if isinstance(steps, int):
            alike = [
                (k.steps, v)
                for k, v in self._service_s.items()
                if type(k) is type(key) and k._replace(steps=0) == key._replace(steps=0)
            ]
            if alike:
                near, seconds = min(alike, key=lambda sv: abs(sv[0] - steps))
                return seconds * (steps + 1) / (near + 1)
        return sum(self._service_s.values()) / len(self._service_s) if self._service_s else 1.0

    def _schedule(self) -> list[tuple[list[WorkItem], float]]:
        """The queued work as the worker will run it, (batch, predicted finish time) in order: the
        running batch's remaining time first, then batches grouped by key as :meth:`_take_batch` does."""
        now = time.monotonic()
        at = now
        if self._running is not None:
            key, started = self._running
            at = max(now, started + self.service_s(key))
        pending = [item for item in self._pending if not item.cancelled and not item.future.done()]
        batches = []
        while pending:
            key = pending[0].key
            batch = [item for item in pending if item.key == key][: self.max_batch_size]
            pending = [item for item in pending if item not in batch]
            at += self.service_s(key)
            batches.append((batch, at))
        return batches

    def expected_wait_s(self) -> float:
        """Predicted seconds until the work running and queued now has been served."""
        schedule = self._schedule()
        if schedule:
            return schedule[-1][1] - time.monotonic()
        if self._running is not None:
            key, started = self._running
            return max(0.0, started + self.service_s(key) - time.monotonic())
        return 0.0

    # --- intake
    def submit(self, key: Hashable, payload: Any, deadline_s: float) -> WorkItem:
        """Accept one request or refuse it at once (429 queue full, 503 closing)."""
        return self.submit_many(key, [payload], deadline_s)[0]

    def submit_many(self, key: Hashable, payloads: Sequence[Any], deadline_s: float) -> list[WorkItem]:
        """Accept every payload of one request, or none: 429 if the queue has no room for all of them
        (``Retry-After`` = the predicted wait for the work ahead), 503 while closing."""
        if self._closing or self._worker is None:
            raise NotReady("the service is shutting down" if self._closing else "the batcher is not running")
        if len(payloads) > self.queue_size:
            raise ValueError(f"{len(payloads)} payloads can never fit a queue of {self.queue_size}")
        if len(self._pending) + len(payloads) > self.queue_size:
            wait = self.expected_wait_s()
            raise QueueFull(
                f"queue full ({len(self._pending)} of {self.queue_size} waiting, {len(payloads)} more "
                f"asked); the work ahead should be done in about {wait:.1f} s",
                retry_after_s=math.ceil(wait),
            )
        now = time.monotonic()
        loop = asyncio.get_running_loop()
        items = [WorkItem(key, payload, loop.create_future(), now, now + deadline_s) for payload in payloads]
        self._pending.extend(items)
        assert self._wakeup is not None
        self._wakeup.set()
        return items

    async def wait(
        self, item: WorkItem, is_disconnected: Callable[[], Awaitable[bool]] | None = None, poll_s: float = 0.05
    ) -> Any:
        """Wait for ``item``'s result (see :meth:`wait_all`)."""
        return (await self.wait_all([item], is_disconnected, poll_s))[0]

    async def wait_all(
        self,
        items: Sequence[WorkItem],
        is_disconnected: Callable[[], Awaitable[bool]] | None = None,
        poll_s: float = 0.05,
    ) -> list[Any]:
        """The results of ``items`` (one request's frames), in order. 504 if one has not started by its
        deadline (work already started is awaited past it); :class:`ClientGone` if the client left;
        any error cancels the request's other items."""
        try:
            while True:
                waiting = [item.future for item in items if not item.future.done()]
                if not waiting:
                    return [item.future.result() for item in items]
                failed = next((item for item in items if item.future.done() and item.future.exception()), None)
                if failed is not None:
                    return [failed.future.result()]  # raises its error
                now = time.monotonic()
                late = [item for item in items if item.started_at is None and item.deadline <= now]
                if late:
                    raise DeadlineExceeded(
                        f"no answer within the deadline of {late[0].deadline - late[0].enqueued_at:.1f} s "
                        "(the work had not started)"
                    )
                unstarted = [item.deadline for item in items if item.started_at is None]
                timeout = min([poll_s] + [d - now for d in unstarted])
                await asyncio.wait(waiting, timeout=max(0.0, timeout), return_when=asyncio.FIRST_COMPLETED)
                if (
                    is_disconnected is not None
                    and not all(item.future.done() for item in items)
                    and await is_disconnected()
                ):
                    raise ClientGone("the client disconnected; its work was cancelled")
        except BaseException:
            for item in items:
                item.cancelled = True
            raise

    # --- worker
    def _take_batch(self) -> list[WorkItem]:
        key = self._pending[0].key
        batch, keep = [], collections.deque()
        while self._pending:
            item = self._pending.popleft()
            if item.key == key and len(batch) < self.max_batch_size:
                batch.append(item)
            else:
                keep.append(item)
        self._pending = keep
        return batch

    def _count_same_key(self, key: Hashable) -> int:
        return sum(1 for item in self._pending if item.key == key and not item.cancelled)

    async def _work(self) -> None:
        assert self._wakeup is not None
        loop = asyncio.get_running_loop()
        while True:
            while not self._pending:
                if self._closing:
                    return
                self._wakeup.clear()
                await self._wakeup.wait()
            first = self._pending[0]
            fill_until = first.enqueued_at + self.max_wait_s
            while (
                not self._closing
                and self._count_same_key(first.key) < self.max_batch_size
                and time.monotonic() < fill_until
            ):
                self._wakeup.clear()
                try:
                    await asyncio.wait_for(self._wakeup.wait(), max(0.0, fill_until - time.monotonic()))
                except asyncio.TimeoutError:
                    break
            now = time.monotonic()
            live = []
            batch = self._take_batch()
            draining_miss = self._closing and now + DRAIN_SAFETY * self.service_s(first.key) > self._drain_deadline
            for item in batch:
                if now >= item.deadline:  # first: a gRPC call past its deadline is cancelled too
                    self._resolve_error(item, DeadlineExceeded("the deadline passed while the request was queued"))
                    self._on_cancelled("deadline", "queued")
                elif item.cancelled or item.future.done():
                    self._resolve_error(item, ClientGone("cancelled before it ran"))
                    self._on_cancelled("client_gone", "queued")
                elif draining_miss:
                    self._resolve_error(item, self._draining_error())
                else:
                    item.started_at = now
                    live.append(item)
            if not live:
                continue
            for item in live:
                item.batch_size = len(live)
            if self._on_batch is not None:
                self._on_batch(len(live))
            started = time.monotonic()
            self._running, self._running_items = (first.key, started), live
            stopped = False
            try:
                arguments = [first.key, [item.payload for item in live]]
                if self._cancellable:
                    arguments.append(functools.partial(_nobody_waits, live))
                results = await loop.run_in_executor(self._executor, self._run_batch, *arguments)
                if len(results) != len(live):
                    raise RuntimeError(f"the pipeline returned {len(results)} outputs for {len(live)} inputs")
            except WorkStopped as exc:  # every request of the batch left or passed its deadline
                stopped = True
                stopped_at = time.monotonic()
                for item in live:
                    reason = "deadline" if stopped_at >= item.deadline else "client_gone"
                    self._resolve_error(item, _stopped_error(item, reason, exc.message))
                    self._on_cancelled(reason, "running")
            except ServiceError as exc:
                for item in live:
                    self._resolve_error(item, exc)
            except Exception as exc:  # the pipeline failed: every item of the batch gets the error
                logger.exception("pipeline batch of %d failed", len(live))
                for item in live:
                    self._resolve_error(item, exc)
            else:
                if self._on_executed is not None:
                    self._on_executed(first.key, len(live), time.monotonic() - started)
                for item, result in zip(live, results):
                    if not item.future.done():
                        item.future.set_result(result)
            finally:
                self._running, self._running_items = None, []
                if not stopped:  # a stopped batch's time says nothing about the key's service time
                    self.observe(first.key, time.monotonic() - started)

    def _draining_error(self) -> NotReady:
        return NotReady(
            "the service is shutting down: this request could not be served within its drain "
            "timeout; retry (another replica)"
        )

    def _shed_unfinishable(self) -> int:
        """503 for every queued item whose batch is predicted to finish after the drain deadline."""
        shed = 0
        now = time.monotonic()
        for batch, finish in self._schedule():
            if now + DRAIN_SAFETY * (finish - now) > self._drain_deadline:
                for item in batch:
                    self._resolve_error(item, self._draining_error())
                    item.cancelled = True
                    shed += 1
        if shed:
            self._pending = collections.deque(item for item in self._pending if not item.future.done())
        return shed

    @staticmethod
    def _resolve_error(item: WorkItem, exc: BaseException) -> None:
        if not item.future.done():
            item.future.set_exception(exc)
            # nobody may await a cancelled item's future; mark the exception retrieved
            item.future.exception()


def _nobody_waits(items: Sequence[WorkItem]) -> bool:
    """The stop check a running batch's pipeline asks between steps (from the worker thread: it only
    reads flags and times): every request of the batch was cancelled or is past its deadline."""
    now = time.monotonic()
    return all(item.cancelled or now >= item.deadline for item in items)


def _stopped_error(item: WorkItem, reason: str, how: str) -> ServiceError:
    if reason == "client_gone":
        return ClientGone(f"the client disconnected; {how}")
    return DeadlineExceeded(
        f"no answer within the deadline of {item.deadline - item.enqueued_at:.1f} s: {how} when it passed"
    )
