"""Per-model inference statistics as Triton's statistics extension reports them (``GET
/v2/models[/{name}[/versions/{v}]]/stats``, the gRPC ``ModelStatistics`` RPC): cumulative counts and
nanoseconds since the service started, fed by the core (:mod:`service.dataplane`: one record per
answered or failed request) and the batcher (one record per pipeline execution).

What each figure measures here, in Triton's words:

- ``inference_count``: frames answered (a request of ``B`` frames counts ``B``);
- ``execution_count``: pipeline batches run (one batch may hold the frames of several requests);
- ``last_inference``: when the last request for the model ended (answered or failed), milliseconds
  since the epoch; 0 before the first;
- ``inference_stats`` (one count a request): ``success`` its time from arrival to the encoded answer,
  ``fail`` the time until it failed (after its model was resolved: bad frames, a full queue, a
  deadline, the client gone, a pipeline error), ``queue`` the wait for the batcher (its longest
  waiting frame), ``compute_input`` decoding its frames, ``compute_infer`` the pipeline batches its
  frames ran in (base, BEV, refiner steps, TTA), ``compute_output`` encoding its outputs;
- ``batch_stats``: per batch size, the pipeline executions of that size and their time
  (``compute_infer``); decoding and encoding happen per request, so a batch's ``compute_input`` and
  ``compute_output`` count its executions with 0 ns;
- ``cache_hit``, ``cache_miss``: always 0 (there is no response cache).

A plain object behind a lock (the batcher's callback and the requests' records run on the event loop,
a reader may run anywhere); it owns no Prometheus metric (those are :mod:`service.telemetry`'s).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Callable


@dataclass
class Duration:
    """Triton's ``StatisticDuration``: how many, and their cumulative nanoseconds."""

    count: int = 0
    ns: int = 0

    def add(self, seconds: float, count: int = 1) -> None:
        self.count += count
        self.ns += max(0, round(float(seconds) * 1e9))

    def as_dict(self) -> dict[str, int]:
        return {"count": self.count, "ns": self.ns}


INFER_STATS = ("success", "fail", "queue", "compute_input", "compute_infer", "compute_output")
CACHE_STATS = ("cache_hit", "cache_miss")  # Triton's response cache: the service has none, always 0


@dataclass
class _Model:
    last_inference_ms: int = 0
    inference_count: int = 0
    execution_count: int = 0
    durations: dict[str, Duration] = field(default_factory=lambda: {k: Duration() for k in INFER_STATS})
    batches: dict[int, Duration] = field(default_factory=dict)  # batch size -> its executions' compute_infer


class ModelStatistics:
    """The cumulative statistics of every model that has served (``clock``: seconds since the epoch)."""

    def __init__(self, clock: Callable[[], float] = time.time):
        self._clock = clock
        self._lock = threading.Lock()
        self._models: dict[str, _Model] = {}

    def _model(self, name: str) -> _Model:
        return self._models.setdefault(name, _Model())

    # --- recording
    def record_success(
        self,
        model: str,
        *,
        frames: int,
        total_s: float,
        queue_s: float,
        compute_input_s: float,
        compute_infer_s: float,
        compute_output_s: float,
    ) -> None:
        """One answered request of ``frames`` frames, its stages in seconds."""
        with self._lock:
            stats = self._model(model)
            stats.inference_count += frames
            stats.last_inference_ms = int(self._clock() * 1000)
            for stage, seconds in (
                ("success", total_s),
                ("queue", queue_s),
                ("compute_input", compute_input_s),
                ("compute_infer", compute_infer_s),
                ("compute_output", compute_output_s),
            ):
                stats.durations[stage].add(seconds)

    def record_failure(self, model: str, seconds: float) -> None:
        """One request for ``model`` that failed after ``seconds``."""
        with self._lock:
            stats = self._model(model)
            stats.last_inference_ms = int(self._clock() * 1000)
            stats.durations["fail"].add(seconds)

    def record_execution(self, model: str, batch_size: int, seconds: float) -> None:
        """One pipeline batch of ``batch_size`` frames that ran ``seconds``."""
        with self._lock:
            stats = self._model(model)
            stats.execution_count += 1
            stats.batches.setdefault(int(batch_size), Duration()).add(seconds)

    # --- reading
    def model_stats(self, name: str, version: str) -> dict:
        """Triton's ``$model_stat`` of ``name`` (all zero before its first request), JSON numbers."""
        with self._lock:
            stats = self._models.get(name) or _Model()
            return {
                "name": name,
                "version": version,
                "last_inference": stats.last_inference_ms,
                "inference_count": stats.inference_count,
                "execution_count": stats.execution_count,
                "inference_stats": {
                    **{k: stats.durations[k].as_dict() for k in INFER_STATS},
                    **{k: Duration().as_dict() for k in CACHE_STATS},
                },
                "batch_stats": [
                    {
                        "batch_size": size,
                        "compute_input": {"count": d.count, "ns": 0},
                        "compute_infer": d.as_dict(),
                        "compute_output": {"count": d.count, "ns": 0},
                    }
                    for size, d in sorted(stats.batches.items())
                ],
            }
