"""What the core (:mod:`service.dataplane`) runs every inference with: check readiness, resolve model
names, validate the parameters, queue the work on the batcher, wait (deadline, disconnect), record
per-stage telemetry.

``ServiceState`` is what the app's lifespan builds and stores on ``app.state.service``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, Awaitable, Callable, NamedTuple

from models.geometry import d4_elements
from models.outputs import OUTPUTS
from models.tta import TTA_MODES
from service.batching import Batcher, ComputeBudget
from service.codecs import DecodedInput, Grid
from service.errors import NotReady, UnprocessableInput, WorkStopped
from service.model_statistics import ModelStatistics
from service.repository import CLIENT_BASE, ModelRepository
from service.settings import ServiceSettings
from service.telemetry import Telemetry

logger = logging.getLogger(__name__)


class BatchKey(NamedTuple):
    """Requests with equal keys may share a pipeline batch."""

    refiner: str
    base: str
    steps: int
    tta: str
    bev: str = "base"  # the refiner's BEV condition: "base" (derived from the base) or "zero"


@dataclass
class ServiceState:
    settings: ServiceSettings
    telemetry: Telemetry
    grid: Grid
    repository: ModelRepository | None = None
    batcher: Batcher | None = None
    budget: ComputeBudget | None = None  # prices requests before they are queued (max_request_cost)
    ready: bool = False
    load_error: str | None = None
    draining: bool = False
    started_at: float = field(default_factory=time.monotonic)
    statistics: ModelStatistics = field(default_factory=ModelStatistics)  # Triton's per-model statistics

    @property
    def shutting_down(self) -> bool:
        return self.draining or (self.batcher is not None and self.batcher.closing)

    def require_ready(self) -> tuple[ModelRepository, Batcher]:
        if self.shutting_down:
            raise NotReady("the service is shutting down; retry (another replica)")
        if self.load_error is not None:
            raise NotReady(f"the model repository failed to load: {self.load_error}", retry_after_s=30)
        if not self.ready or self.repository is None or self.batcher is None:
            raise NotReady("the models are still loading and warming up", retry_after_s=2)
        return self.repository, self.batcher

    async def drain(self) -> None:
        """Stop intake and drain the batcher within ``drain_timeout_s`` (idempotent; see
        :meth:`service.batching.Batcher.close`)."""
        self.draining = True
        if self.batcher is not None:
            await self.batcher.close(self.settings.drain_timeout_s)

    def repository_or_503(self) -> ModelRepository:
        return self.require_ready()[0]


@dataclass
class InferenceResult:
    """A pipeline output plus what the service measured around it (seconds)."""

    output: Any  # models.pipeline.PipelineOutput
    key: BatchKey
    queue_s: float
    batch_size: int
    decode_s: float
    timings: dict[str, float] = field(default_factory=dict)
    batch_started_at: float | None = None  # when its pipeline batch started (shared by the batch's frames)


def run_pipeline_batch(
    repository: ModelRepository,
    key: BatchKey,
    payloads: list[DecodedInput],
    cancelled: Callable[[], bool] | None = None,
) -> list[Any]:
    """Worker-thread side: one ``run_batch`` call for requests sharing ``key``; ``cancelled`` is asked
    between correction steps (:class:`service.errors.WorkStopped` when it says stop)."""
    from models.pipeline import PipelineCancelled, PipelineRequest

    repository.apply_threads()
    pipe = repository.pipeline(key.refiner, key.base)
    requests = [
        PipelineRequest(
            occupancy=p.occupancy, base_labels=p.base_labels, scan=p.scan, steps=key.steps, tta=key.tta, bev=key.bev
        )
        for p in payloads
    ]
    try:
        return pipe.run_batch(requests, cancelled=cancelled)
    except PipelineCancelled as exc:
        last = "" if exc.last_step_s is None else f" (the last took {exc.last_step_s:.2f} s)"
        raise WorkStopped(f"its work stopped after {exc.steps} correction steps{last}") from None


def resolve_key(
    state: ServiceState,
    model: str | None,
    base: str | None,
    steps: int | None,
    tta: str | None,
    client_base: bool,
    bev: str | None = None,
) -> BatchKey:
    """Validated batch key; 404 for unknown names, 422 for parameters out of range."""
    repository, _ = state.require_ready()
    refiner, base_name = repository.resolve(model, base, client_base)
    settings = state.settings
    steps = settings.default_steps if steps is None else int(steps)
    if not 0 <= steps <= settings.max_steps:
        raise UnprocessableInput(f"steps must lie in 0..{settings.max_steps} (0 = base only), got {steps}")
    tta = tta or settings.default_tta
    if tta not in TTA_MODES:
        raise UnprocessableInput(f"tta must be one of {TTA_MODES}, got {tta!r}")
    if tta == "d4" and state.grid.shape[0] != state.grid.shape[1]:
        raise UnprocessableInput(
            f"tta=d4 rotates the x-y plane and needs a square grid; this grid is {state.grid.shape}"
        )
    from models.pipeline import BEV_MODES

    bev = bev or "base"
    if bev not in BEV_MODES:
        raise UnprocessableInput(
            f"bev must be one of {BEV_MODES} (base: derived from the base prediction, the "
            f"default; zero: the official no-TTA script's all-zero BEV), got {bev!r}"
        )
    key = BatchKey(refiner, base_name, steps, tta, bev)
    if state.budget is not None:
        state.budget.check(key.refiner, _base_run(key), key.steps, len(d4_elements(key.tta)), key.tta)
    return key


def _base_run(key: BatchKey) -> str | None:
    """The base the pipeline runs for ``key`` (None: the client sent its own base prediction)."""
    return None if key.base == CLIENT_BASE else key.base


def price(state: ServiceState, key: BatchKey) -> float | None:
    """``key``'s predicted seconds of the pipeline worker (:class:`ComputeBudget`), None if unpriced."""
    if state.budget is None:
        return None
    return state.budget.price(key.refiner, _base_run(key), key.steps, len(d4_elements(key.tta)))


def check_outputs(names: tuple[str, ...], key: BatchKey) -> None:
    """422 before any model runs for an output this request cannot give (one that needs a refiner
    step, with steps = 0)."""
    for name in names:
        if OUTPUTS.get(name).needs_steps and key.steps == 0:
            raise UnprocessableInput(f"{name} needs at least one refiner step (steps >= 1); this request has steps=0")


async def run_inferences(
    state: ServiceState,
    key: BatchKey,
    frames: list[DecodedInput],
    decode_s: float,
    is_disconnected: Callable[[], Awaitable[bool]] | None,
    deadline_s: float | None = None,
) -> list[InferenceResult]:
    """Queue the frames of one request together (all admitted or none: a refused request holds no
    queue slot) and wait for every pipeline output; an error on one frame cancels the others. The
    deadline is ``request_deadline_s``, or the caller's own ``deadline_s`` (a gRPC call's) if sooner."""
    repository, batcher = state.require_ready()
    for decoded in frames:
        if (
            key.base != CLIENT_BASE
            and decoded.scan is None
            and getattr(repository.models[key.base].module, "needs_scan", False)
        ):
            raise UnprocessableInput(f"base {key.base} works on the raw scan: send input=scan (float32 N x 4)")
        if decoded.occupancy is None and key.base != CLIENT_BASE:
            raise UnprocessableInput("the request holds no sweep occupancy for the base to complete")
        if decoded.occupancy is None and key.steps >= 1:
            raise UnprocessableInput(
                "the refiner conditions on the sweep: send its packed occupancy with the base prediction (or steps=0)"
            )
    deadline = (
        state.settings.request_deadline_s if deadline_s is None else min(deadline_s, state.settings.request_deadline_s)
    )
    items = batcher.submit_many(key, frames, deadline)
    state.telemetry.in_flight.inc(len(items))
    try:
        outputs = await batcher.wait_all(items, is_disconnected)
    finally:
        state.telemetry.in_flight.dec(len(items))
    return [_observed(state, key, item, output, decode_s) for item, output in zip(items, outputs)]


def _observed(state: ServiceState, key: BatchKey, item, output, decode_s: float) -> InferenceResult:
    """Record one frame's per-stage telemetry; its :class:`InferenceResult`."""
    telemetry = state.telemetry
    timings = dict(getattr(output, "timings", {}) or {})
    if state.budget is not None:
        state.budget.observe(key.refiner, _base_run(key), timings)
    model = key.refiner
    telemetry.observe_stage("queue", model, item.queue_s)
    telemetry.observe_stage("decode", model, decode_s)
    for stage in ("base", "bev", "tta"):
        if isinstance(timings.get(stage), (int, float)):
            telemetry.observe_stage(stage, model, timings[stage])
    for seconds in timings.get("refiner_conditioning", []) or []:
        telemetry.observe_stage("conditioning", model, seconds)
    for step_s in timings.get("refiner_steps", []) or []:
        telemetry.observe_stage("refiner_step", model, step_s)
    return InferenceResult(output, key, item.queue_s, item.batch_size, decode_s, timings, item.started_at)


def timing_summary(result: InferenceResult, encode_s: float, total_s: float) -> dict[str, float]:
    """Stage -> seconds for the body and the ``Server-Timing`` header."""
    summary = {"queue": result.queue_s, "decode": result.decode_s}
    for stage in ("base", "bev", "refiner", "tta"):
        value = result.timings.get(stage)
        if isinstance(value, (int, float)):
            summary[stage] = float(value)
    summary["encode"] = encode_s
    summary["total"] = total_s
    return summary


def finish(
    state: ServiceState, result: InferenceResult, encode_s: float, started: float
) -> tuple[dict, dict[str, str]]:
    """Record the end-to-end latency; return (body metadata, response headers)."""
    total_s = time.monotonic() - started
    telemetry = state.telemetry
    telemetry.observe_stage("encode", result.key.refiner, encode_s)
    telemetry.observe_stage("total", result.key.refiner, total_s)
    telemetry.record_end_to_end(total_s)
    timings = timing_summary(result, encode_s, total_s)
    rate = telemetry.rate_fps()
    dw = telemetry.dw_estimates(result.key.refiner)
    meta = {
        "model": result.key.refiner,
        "base": result.key.base,
        "steps": result.key.steps,
        "tta": result.key.tta,
        "bev": result.key.bev,
        "batch_size": result.batch_size,
        "timings_s": timings,
        "refiner_steps_s": [float(s) for s in result.timings.get("refiner_steps", []) or []],
        "end_to_end_fps": rate,
        "dw_vru_iou": dw,
    }
    headers = {
        "Server-Timing": ", ".join(f"{k};dur={v * 1000:.2f}" for k, v in timings.items()),
        "X-GSSC-Model": result.key.refiner,
        "X-GSSC-Base": result.key.base,
        "X-GSSC-Steps": str(result.key.steps),
        "X-GSSC-TTA": result.key.tta,
        "X-GSSC-BEV": result.key.bev,
    }
    if rate is not None:
        headers["X-GSSC-End-To-End-FPS"] = f"{rate:.4f}"
    if dw is not None:
        headers["X-GSSC-DW-VRU-IoU"] = ";".join(f"{w}={v:.4f}" for w, v in dw.items())
    return meta, headers
