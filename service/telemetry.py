"""Telemetry: every Prometheus metric of the service, declared once, here, with units in the names.

- ``gssc_requests_total{route,model,status,protocol}``: every answered request (protocol ``http``:
  route = the route template, status = the HTTP status; ``grpc``: route = the full method name,
  status = the gRPC status code's name);
- ``gssc_stage_latency_seconds{stage,model}``: queue, decode, base, bev, conditioning (a view's, once
  a view), refiner_step (a view's correction step: the denoiser forward and the scheduler's update),
  tta, encode, total, per served refiner (``model``, the label ``gssc_requests_total`` carries);
- ``gssc_batch_size``: requests per pipeline batch;
- ``gssc_requests_in_flight``: accepted work not answered yet;
- ``gssc_queue_depth`` / ``gssc_queue_capacity``: requests waiting in the batcher's queue and how many
  may (``queue_size``; one more is answered 429);
- ``gssc_ready``: 1 while the service reports ready (``/readyz``), else 0;
- ``gssc_latency_objective_seconds``: the p95 end-to-end latency the shipped alert holds the service to
  (``latency_objective_s``);
- ``gssc_work_cancelled_total{reason,stage}``: accepted work nobody waited for any more (reason
  ``client_gone``: the client disconnected or cancelled its call; ``deadline``: its deadline passed),
  skipped while ``queued`` or stopped between two correction steps while ``running``;
- ``gssc_end_to_end_fps``: the rolling end-to-end rate, 1 / mean total latency of the last
  ``window`` answered inference requests (the rate one sensor stream gets when it sends its next
  sweep as soon as the previous answer arrives);
- ``gssc_dw_vru_iou{model,window_s}``: DW-VRU-IoU (a fraction, docs/method.md, "Metrics (DW-IoU)") from the model card's
  validated person / bicyclist / motorcyclist IoUs at that rate, per reaction window;
- ``gssc_validated_vru_iou{model,class_name}``: those validated IoUs (fractions) themselves.

Each app owns one :class:`Telemetry` with its own registry, so several apps in one test process
never collide.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

from models.metrics import dw_vru_iou

CANCEL_REASONS = ("client_gone", "deadline")
STAGES = ("queue", "decode", "base", "bev", "conditioning", "refiner_step", "tta", "encode", "total")
DW_WINDOWS_S = (0.5, 1.0, 2.0, 2.5)
VRU_NAMES = ("person", "bicyclist", "motorcyclist")
# Seconds: 1, 2.5, 5, 7.5 a decade from 1 ms (a GPU's refiner step) to 10 s, every 2.5 s from 10 s to
# 30 s (a CPU's step, a CPU's whole request), then up to the default request deadline (300 s).
_LATENCY_BUCKETS_S = (
    *(m * 10.0**e for e in range(-3, 1) for m in (1.0, 2.5, 5.0, 7.5)),
    *(10.0 + 2.5 * i for i in range(9)),
    40.0, 50.0, 60.0, 90.0, 120.0, 180.0, 240.0, 300.0,
)  # fmt: skip
METRICS_CONTENT_TYPE = CONTENT_TYPE_LATEST


def window_label(window_s: float) -> str:
    return f"{window_s:g}"


def batch_size_buckets(max_batch_size: int) -> tuple[float, ...]:
    """Upper bounds k + 1/2 for k = 0 .. ``max_batch_size``: every batch size has a bucket of its own,
    centred on it. ``histogram_quantile`` interpolates linearly inside the bucket a quantile falls in,
    so a bucket (k - 1/2, k + 1/2] holding every batch reads k at the median; a bucket (0, 1] would
    read 0.5 for batches that all held one request."""
    return tuple(k + 0.5 for k in range(max_batch_size + 1))


class Telemetry:
    """The service's metrics and the rolling end-to-end rate."""

    def __init__(
        self,
        max_batch_size: int = 64,
        rate_window: int = 64,
        queue_size: int = 16,
        latency_objective_s: float = 30.0,
    ):
        self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter(
            "gssc_requests_total",
            "Answered requests by route template (gRPC: method), model, status (HTTP "
            "status; gRPC: code name) and protocol (http, grpc).",
            ("route", "model", "status", "protocol"),
            registry=self.registry,
        )
        self.stage_latency = Histogram(
            "gssc_stage_latency_seconds",
            "Latency per stage of an inference request, seconds, by the refiner it ran on (model).",
            ("stage", "model"),
            buckets=_LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.batch_size = Histogram(
            "gssc_batch_size",
            "Requests per pipeline batch.",
            buckets=batch_size_buckets(max_batch_size),
            registry=self.registry,
        )
        self.in_flight = Gauge(
            "gssc_requests_in_flight", "Accepted inference requests not answered yet.", registry=self.registry
        )
        self.queue_depth = Gauge("gssc_queue_depth", "Requests waiting in the batcher's queue.", registry=self.registry)
        self.queue_capacity = Gauge(
            "gssc_queue_capacity",
            "Requests that may wait in the batcher's queue (queue_size); one more is answered 429.",
            registry=self.registry,
        )
        self.queue_capacity.set(queue_size)
        self.ready = Gauge("gssc_ready", "1 while the service reports ready (/readyz), else 0.", registry=self.registry)
        self.latency_objective = Gauge(
            "gssc_latency_objective_seconds",
            "The p95 end-to-end latency objective of the shipped alert (latency_objective_s), seconds.",
            registry=self.registry,
        )
        self.latency_objective.set(latency_objective_s)
        self.work_cancelled = Counter(
            "gssc_work_cancelled",
            "Accepted inference work nobody waited for any more, skipped (queued) or stopped within a step (running).",
            ("reason", "stage"),
            registry=self.registry,
        )
        for reason in CANCEL_REASONS:
            for stage in ("queued", "running"):
                self.work_cancelled.labels(reason, stage)
        self.end_to_end_fps = Gauge(
            "gssc_end_to_end_fps",
            "Rolling end-to-end rate, 1 / mean total latency, frames per second.",
            registry=self.registry,
        )
        self.dw_vru_iou = Gauge(
            "gssc_dw_vru_iou",
            "DW-VRU-IoU (fraction) from the validated VRU IoUs at the measured rate.",
            ("model", "window_s"),
            registry=self.registry,
        )
        self.validated_vru_iou = Gauge(
            "gssc_validated_vru_iou",
            "Validated per-class IoU (fraction) from the model card.",
            ("model", "class_name"),
            registry=self.registry,
        )
        self.execution_path = Gauge(
            "gssc_refiner_execution_path",
            "1 for the execution path each refiner runs on (GSSC_EXECUTION_PATH "
            "resolved: auto picks by the refiner's stored fidelity gate).",
            ("model", "path"),
            registry=self.registry,
        )
        self._totals_s: collections.deque[float] = collections.deque(maxlen=rate_window)
        self._vru_ious: dict[str, tuple[float, float, float]] = {}
        self._lock = threading.Lock()

    # --- wiring
    def expose_model(self, model: str) -> None:
        """Expose every stage of ``model`` (a served refiner) from the start, before its first request."""
        for stage in STAGES:
            self.stage_latency.labels(stage, model)

    def watch(self, ready: Callable[[], bool], queued: Callable[[], int]) -> None:
        """Read readiness and the queue's depth from these callables at each scrape."""
        self.ready.set_function(lambda: 1.0 if ready() else 0.0)
        self.queue_depth.set_function(lambda: float(queued()))

    # --- recording
    def count_request(self, route: str, model: str, status: int | str, protocol: str = "http") -> None:
        self.requests.labels(route, model, str(status), protocol).inc()

    def observe_stage(self, stage: str, model: str, seconds: float) -> None:
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r}; known: {STAGES}")
        self.stage_latency.labels(stage, model).observe(max(0.0, float(seconds)))

    def count_cancelled(self, reason: str, stage: str) -> None:
        self.work_cancelled.labels(reason, stage).inc()

    def observe_batch(self, size: int) -> None:
        self.batch_size.observe(size)

    def set_validated_vru_iou(self, model: str, vru_ious: tuple[float, float, float]) -> None:
        """Register a model's validated (person, bicyclist, motorcyclist) IoUs, fractions."""
        with self._lock:
            self._vru_ious[model] = tuple(float(v) for v in vru_ious)  # type: ignore[assignment]
        for name, value in zip(VRU_NAMES, vru_ious):
            self.validated_vru_iou.labels(model, name).set(value)
        self._update_dw()

    def set_execution_path(self, model: str, path: str) -> None:
        """Record the execution path ``model`` (a refiner) runs on."""
        self.execution_path.labels(model, path).set(1)

    def record_end_to_end(self, total_s: float) -> None:
        """One answered inference request of ``total_s`` seconds end to end."""
        with self._lock:
            self._totals_s.append(float(total_s))
        self._update_dw()

    # --- reading
    def rate_fps(self) -> float | None:
        with self._lock:
            if not self._totals_s:
                return None
            mean = sum(self._totals_s) / len(self._totals_s)
        return 1.0 / mean if mean > 0 else None

    def dw_estimates(self, model: str) -> dict[str, float] | None:
        """DW-VRU-IoU per reaction window (fractions) for ``model`` at the current rate, or None."""
        rate = self.rate_fps()
        with self._lock:
            ious = self._vru_ious.get(model)
        if rate is None or ious is None:
            return None
        return {window_label(w): dw_vru_iou(ious, rate, w) for w in DW_WINDOWS_S}

    def _update_dw(self) -> None:
        rate = self.rate_fps()
        if rate is None:
            return
        self.end_to_end_fps.set(rate)
        with self._lock:
            models = dict(self._vru_ious)
        for model, ious in models.items():
            for w in DW_WINDOWS_S:
                self.dw_vru_iou.labels(model, window_label(w)).set(dw_vru_iou(ious, rate, w))

    def render(self) -> bytes:
        return generate_latest(self.registry)
