"""Dynamic batching: a bounded queue in front of one worker thread that runs the pipeline.

Requests with the same batch key (model, base, steps, TTA, outputs) are grouped, up to
``max_batch_size``, waiting at most ``max_wait_s`` after the oldest one arrived. Rules:

- a full queue refuses new work at once with 429 and ``Retry-After`` (:class:`QueueFull`);
- a closing batcher refuses new work with 503 (:class:`NotReady`);
- a request not answered by its deadline gets 504 (:class:`DeadlineExceeded`); if it was still
  queued, its work is skipped;
- a request whose client disconnected is cancelled: skipped if still queued, its result dropped if
  its batch already ran (a forward pass cannot be interrupted);
- shutdown (:meth:`Batcher.close`) stops intake and drains what was accepted;
- every accepted request's future is resolved exactly once (result or error), and the number of
  outputs of a batch is checked against the number of inputs.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Awaitable, Callable, Hashable, Sequence

from service.errors import ClientGone, DeadlineExceeded, NotReady, QueueFull, ServiceError

logger = logging.getLogger(__name__)

RunBatch = Callable[[Hashable, Sequence[Any]], Sequence[Any]]


@dataclass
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

    def __init__(self, run_batch: RunBatch, *, max_batch_size: int, max_wait_s: float, queue_size: int,
                 on_batch: Callable[[int], None] | None = None):
        if max_batch_size < 1 or queue_size < 1 or max_wait_s < 0:
            raise ValueError("max_batch_size and queue_size must be >= 1 and max_wait_s >= 0")
        self._run_batch = run_batch
        self.max_batch_size = max_batch_size
        self.max_wait_s = max_wait_s
        self.queue_size = queue_size
        self._on_batch = on_batch
        self._pending: collections.deque[WorkItem] = collections.deque()
        self._wakeup: asyncio.Event | None = None
        self._worker: asyncio.Task | None = None
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="gssc-pipeline")
        self._closing = False
        self._running_batch = 0
        self._batch_time_s = 1.0  # running mean of one batch's duration, for Retry-After

    # --- lifecycle
    def start(self) -> None:
        if self._worker is None:
            self._wakeup = asyncio.Event()
            self._worker = asyncio.get_running_loop().create_task(self._work(), name="gssc-batcher")

    async def close(self, drain_timeout_s: float = 30.0) -> None:
        """Stop intake, let accepted work finish (up to ``drain_timeout_s``), then stop the worker.
        Work still queued after the timeout is answered with 503."""
        self._closing = True
        if self._wakeup is not None:
            self._wakeup.set()
        if self._worker is not None:
            try:
                await asyncio.wait_for(asyncio.shield(self._worker), drain_timeout_s)
            except asyncio.TimeoutError:
                logger.warning("drain timed out after %.1f s; %d queued requests get 503", drain_timeout_s, len(self._pending))
        while self._pending:
            self._resolve_error(self._pending.popleft(), NotReady("the service is shutting down"))
        if self._worker is not None and not self._worker.done():
            self._worker.cancel()
        self._executor.shutdown(wait=False, cancel_futures=True)

    @property
    def closing(self) -> bool:
        return self._closing

    @property
    def queued(self) -> int:
        return len(self._pending)

    # --- intake
    def submit(self, key: Hashable, payload: Any, deadline_s: float) -> WorkItem:
        """Accept one request or refuse it at once (429 queue full, 503 closing)."""
        if self._closing or self._worker is None:
            raise NotReady("the service is shutting down" if self._closing else "the batcher is not running")
        if len(self._pending) >= self.queue_size:
            wait = math.ceil((len(self._pending) / self.max_batch_size + 1) * self._batch_time_s)
            raise QueueFull(f"queue full ({len(self._pending)} requests waiting); retry later", retry_after_s=wait)
        now = time.monotonic()
        item = WorkItem(key, payload, asyncio.get_running_loop().create_future(), now, now + deadline_s)
        self._pending.append(item)
        assert self._wakeup is not None
        self._wakeup.set()
        return item

    async def wait(self, item: WorkItem, is_disconnected: Callable[[], Awaitable[bool]] | None = None,
                   poll_s: float = 0.05) -> Any:
        """Wait for ``item``'s result; 504 past its deadline, :class:`ClientGone` if the client left."""
        while True:
            remaining = item.deadline - time.monotonic()
            if remaining <= 0:
                item.cancelled = True
                if item.future.done():  # finished at the last moment: deliver it
                    return item.future.result()
                raise DeadlineExceeded(f"no answer within the deadline of {item.deadline - item.enqueued_at:.1f} s")
            done, _ = await asyncio.wait({item.future}, timeout=min(poll_s, remaining))
            if done:
                return item.future.result()
            if is_disconnected is not None and await is_disconnected():
                item.cancelled = True
                raise ClientGone("the client disconnected; its work was cancelled")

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
            while (not self._closing and self._count_same_key(first.key) < self.max_batch_size
                   and time.monotonic() < fill_until):
                self._wakeup.clear()
                try:
                    await asyncio.wait_for(self._wakeup.wait(), max(0.0, fill_until - time.monotonic()))
                except asyncio.TimeoutError:
                    break
            now = time.monotonic()
            live = []
            for item in self._take_batch():
                if item.cancelled or item.future.done():
                    self._resolve_error(item, ClientGone("cancelled before it ran"))
                elif now >= item.deadline:
                    self._resolve_error(item, DeadlineExceeded("the deadline passed while the request was queued"))
                else:
                    item.started_at = now
                    live.append(item)
            if not live:
                continue
            for item in live:
                item.batch_size = len(live)
            if self._on_batch is not None:
                self._on_batch(len(live))
            self._running_batch = len(live)
            started = time.monotonic()
            try:
                results = await loop.run_in_executor(
                    self._executor, self._run_batch, first.key, [item.payload for item in live])
                if len(results) != len(live):
                    raise RuntimeError(f"the pipeline returned {len(results)} outputs for {len(live)} inputs")
            except ServiceError as exc:
                for item in live:
                    self._resolve_error(item, exc)
            except Exception as exc:  # the pipeline failed: every item of the batch gets the error
                logger.exception("pipeline batch of %d failed", len(live))
                for item in live:
                    self._resolve_error(item, exc)
            else:
                for item, result in zip(live, results):
                    if not item.future.done():
                        item.future.set_result(result)
            finally:
                self._running_batch = 0
                self._batch_time_s = 0.8 * self._batch_time_s + 0.2 * (time.monotonic() - started)

    @staticmethod
    def _resolve_error(item: WorkItem, exc: BaseException) -> None:
        if not item.future.done():
            item.future.set_exception(exc)
            # nobody may await a cancelled item's future; mark the exception retrieved
            item.future.exception()
