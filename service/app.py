"""The app factory. ``create_app(settings)`` builds the FastAPI app around the protocol-neutral core
(:class:`service.dataplane.DataPlane`) and owns every frontend's lifespan: it starts the gRPC
frontend when ``grpc_port`` is set, starts loading the model repository (the bundled ``models/zoo``
unless configured) and warming every model up in the background, and only then reports ready:
liveness answers 200 from the first moment, readiness 503 until warm-up finishes. Shutdown drains
accepted requests, then stops gRPC.

Run it with ``gssc serve`` or ``uvicorn --factory service.app:create_app`` (the same app: with
``GSSC_GRPC_PORT`` set, both serve gRPC).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import gc
import importlib
import importlib.util
import json
import logging
import time

import numpy as np
from fastapi import FastAPI
from fastapi.responses import Response
from starlette.middleware.cors import CORSMiddleware

from service.api_docs import install_api_docs
from service.batching import Batcher, ComputeBudget
from service.codecs import Grid
from service.dataplane import DataPlane
from service.errors import install_error_handlers
from service.grpc_server import GrpcServer
from service.inference import ServiceState, price, run_pipeline_batch
from service.repository import CLIENT_BASE, ModelRepository, validated_vru_iou
from service.routes import health, oip, v1
from service.security import (
    CORS_EXPOSED_HEADERS,
    CORS_METHODS,
    CORS_REQUEST_HEADERS,
    HostPolicy,
    RequestGuard,
    redact_tokens_in_access_log,
)
from service.settings import ServiceSettings, get_settings
from service.telemetry import METRICS_CONTENT_TYPE, Telemetry

logger = logging.getLogger(__name__)

VIEWER_MODULE = "service.viewer"
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"  # as `gssc`'s own (clients.cli)
MEASURE_RUNS = 2  # the step and base times the budget starts from: the fastest of these warm runs


class RequestCounter:
    """ASGI middleware: counts every HTTP request by route template, model and status."""

    def __init__(self, app, telemetry: Telemetry):
        self.app = app
        self.telemetry = telemetry

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = {"code": 500}

        async def send_and_record(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_and_record)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            model = (scope.get("gssc") or {}).get("model", "")
            self.telemetry.count_request(template, model, status["code"])


async def _load_models(state: ServiceState) -> None:
    """Load, warm up, start the batcher, then report ready (runs as a background task)."""
    settings = state.settings
    try:
        started = time.monotonic()
        repository = ModelRepository(
            settings.model_repository,
            grid_shape=settings.grid_shape,
            device=settings.device,
            dtype=settings.dtype,
            execution_path=settings.execution_path,
            torch_threads=settings.torch_threads,
            compile_cache_dir=settings.compile_cache_dir,
            base_execution_path=settings.base_execution_path,
        )
        # a thread of its own, not the loop's default executor: asyncio.run joins that one at exit, so a
        # SIGTERM during a long warm-up (a compile) would wait for it; service.server exits without it
        loading = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="gssc-load")
        loop = asyncio.get_running_loop()
        try:
            await loop.run_in_executor(loading, repository.load)
            await loop.run_in_executor(loading, repository.warm_up, settings.warmup_runs, settings.max_batch_size)
            if settings.warmup_runs > 0:  # a warm pipeline: the step and base times the budget prices with
                await loop.run_in_executor(loading, measure_costs, repository, state.budget)
        finally:
            loading.shutdown(wait=False)
        if settings.warmup_delay_s:
            await asyncio.sleep(settings.warmup_delay_s)
        for name in repository.refiner_names():
            state.telemetry.expose_model(name)
            path = repository.execution_path_of(name)
            if path is not None:
                state.telemetry.set_execution_path(name, path)
            vru = validated_vru_iou(repository.models[name].card)
            if vru is None:
                logger.warning("model %s: its card holds no validated VRU IoUs; no DW-VRU-IoU gauge", name)
            else:
                state.telemetry.set_validated_vru_iou(name, vru)
        batcher = Batcher(
            # the pipeline asks between steps whether anyone still waits (a client gone, a deadline passed)
            lambda key, payloads, cancelled: run_pipeline_batch(repository, key, payloads, cancelled),
            cancellable=True,
            on_cancelled=state.telemetry.count_cancelled,
            max_batch_size=settings.max_batch_size,
            max_wait_s=settings.max_wait_ms / 1000.0,
            queue_size=settings.queue_size,
            on_batch=state.telemetry.observe_batch,
            on_executed=lambda key, size, seconds: state.statistics.record_execution(key.refiner, size, seconds),
            estimate=lambda key: price(state, key),  # Retry-After on a cold server: the measured step time
        )
        batcher.start()
        # the loaded models are millions of long-lived objects: a full garbage collection walking them
        # holds the GIL for 0.15 s (a body of 260,000 empty lists set off one per 0.1 s), so they move
        # to the permanent generation, which collections do not walk
        gc.freeze()
        state.repository, state.batcher = repository, batcher
        state.ready = True
        logger.info(
            "ready: refiners %s, bases %s from %s (%.1f s)",
            repository.refiner_names(),
            repository.base_names(),
            repository.root,
            time.monotonic() - started,
        )
    except asyncio.CancelledError:
        raise
    except Exception as exc:  # readiness reports it; liveness stays up so the error can be read
        state.load_error = f"{type(exc).__name__}: {exc}"
        logger.exception("loading the model repository failed")


def measure_costs(repository: ModelRepository, budget: ComputeBudget) -> None:
    """Warm runs of every refiner on its default base (the warm-up's dummy sweep, its warm-up step
    count): the step and base times :class:`ComputeBudget` prices requests with from the start. Refiners
    of one network (architecture and configuration) on one execution path cost the same, whatever their
    weights: the first of them is measured, the others take its times."""
    occupancy = np.zeros(repository.grid_shape, dtype=bool)
    occupancy[: repository.grid_shape[0] // 4, :, : max(1, repository.grid_shape[2] // 8)] = True  # a ground slab
    measured: dict[str, tuple[str, dict]] = {}  # network and path -> (the refiner measured, its timings)
    for refiner in repository.refiner_names():
        base = repository.default_base or CLIENT_BASE
        steps = 2 if repository.compiles(refiner) else 1
        card = repository.models[refiner].card
        network = json.dumps(
            [card.architecture, card.config, repository.execution_path_of(refiner)], sort_keys=True, default=str
        )
        if network in measured:
            like, fastest = measured[network]
            budget.observe(refiner, None if base == CLIENT_BASE else base, fastest)
            logger.info("priced %s as %s (the same network on the same path)", refiner, like)
            continue
        pipe = repository.pipeline(refiner, base)
        runs = []
        for _ in range(MEASURE_RUNS):
            if base == CLIENT_BASE:
                labels = np.where(occupancy, 9, 0).astype(np.uint8)
                output = pipe(occupancy=occupancy, base_labels=labels, steps=steps)
            else:
                output = pipe(occupancy=occupancy, steps=steps)
            logger.debug("measured %s: %s", refiner, output.timings)
            runs.append(output.timings)
        # the fastest run: a neighbour's burst of CPU during start-up (a test server exiting, a build)
        # otherwise prices every request, and the Retry-After of a cold server, by its slowdown
        fastest = min(runs, key=_priced_work_s)
        budget.observe(refiner, None if base == CLIENT_BASE else base, fastest)
        measured[network] = (refiner, fastest)
        logger.info(
            "priced %s: %.1f ms a refiner step, %.1f ms a view's conditioning, %s base %.1f ms (the faster of %d "
            "warm runs of steps=%d)",
            refiner,
            1000 * budget.step_s.get(refiner, 0.0),
            1000 * budget.cond_s.get(refiner, 0.0),
            base,
            1000 * budget.base_s.get(base, 0.0),
            MEASURE_RUNS,
            steps,
        )


def _priced_work_s(timings: dict) -> float:
    """The seconds of a run that the compute budget prices: the base, the views' conditioning, the steps."""
    parts = [
        timings.get("base") or 0.0,
        *(timings.get("refiner_conditioning") or []),
        *(timings.get("refiner_steps") or []),
    ]
    return float(sum(parts))


def log_to_stderr(level: str) -> None:
    """Send the service's log records to stderr when nothing else takes them: ``uvicorn --factory``
    configures only uvicorn's own loggers, so without this no line of the application would appear
    (``gssc serve`` and a test run configure the root logger themselves; then this does nothing)."""
    if not logging.getLogger().handlers:
        logging.basicConfig(level=level.upper(), format=LOG_FORMAT)


def create_app(settings: ServiceSettings | None = None) -> FastAPI:
    """Build the app. ``settings=None`` reads :func:`service.settings.get_settings`."""
    settings = settings or get_settings()
    log_to_stderr(settings.log_level)
    telemetry = Telemetry(
        max_batch_size=settings.max_batch_size,
        queue_size=settings.queue_size,
        latency_objective_s=settings.latency_objective_s,
    )
    state = ServiceState(
        settings=settings,
        telemetry=telemetry,
        grid=Grid(tuple(settings.grid_shape)),
        budget=ComputeBudget(settings.max_request_cost),
    )

    plane = DataPlane(state)
    telemetry.watch(
        ready=lambda: plane.ready().ready, queued=lambda: 0 if state.batcher is None else state.batcher.queued
    )

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        grpc = GrpcServer(plane) if settings.grpc_port else None
        if grpc is not None:  # listening from the start: UNAVAILABLE until the models are warm
            await grpc.start()
        loader = asyncio.get_running_loop().create_task(_load_models(state), name="gssc-load-models")
        try:
            yield
        finally:
            if not loader.done():
                loader.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await loader
            await state.drain()  # already done under `gssc serve` (service.server), idempotent
            state.ready = False
            if grpc is not None:  # after the drain: accepted gRPC calls are answered as HTTP requests are
                await grpc.stop()
            logger.info("shut down")

    # FastAPI's own /docs, /redoc load their assets from a CDN and ignore the token: service.api_docs
    app = FastAPI(
        title="gssc-serve",
        version="1",
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
        description="LiDAR semantic scene completion with the S2D2 one-step refiner: REST, "
        "the Open Inference Protocol v2 and Prometheus metrics.",
    )
    app.state.service = state
    app.state.dataplane = plane
    install_error_handlers(app)
    # outermost last: the counter sees every answer, the guard runs before CORS and the routes
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(settings.cors_origins),
            allow_methods=list(CORS_METHODS),
            allow_headers=list(CORS_REQUEST_HEADERS),
            expose_headers=list(CORS_EXPOSED_HEADERS),
        )
    app.add_middleware(RequestGuard, hosts=HostPolicy.from_settings(settings), cors_origins=settings.cors_origins)
    app.add_middleware(RequestCounter, telemetry=telemetry)
    redact_tokens_in_access_log()
    app.include_router(health.router)
    app.include_router(v1.router)
    app.include_router(oip.router)

    @app.get("/metrics", tags=["telemetry"], summary="Prometheus metrics")
    async def metrics() -> Response:
        return Response(telemetry.render(), media_type=METRICS_CONTENT_TYPE)

    install_api_docs(app, settings.api_docs)
    if importlib.util.find_spec(VIEWER_MODULE) is not None:
        app.include_router(importlib.import_module(VIEWER_MODULE).router)
    return app
