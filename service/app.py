"""The app factory. ``create_app(settings)`` builds the FastAPI app; its lifespan starts loading the
model repository (the bundled ``models/zoo`` unless configured) and warming every model up in the
background, and only then reports ready: liveness answers 200 from the first moment, readiness
503 until warm-up finishes. Shutdown drains accepted requests.

Run it with ``gssc serve`` or ``uvicorn --factory service.app:create_app``.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import importlib.util
import logging
import time

from fastapi import FastAPI
from fastapi.responses import Response

from service.batching import Batcher
from service.codecs import Grid
from service.errors import install_error_handlers
from service.inference import ServiceState, run_pipeline_batch
from service.repository import ModelRepository, validated_vru_iou
from service.routes import health, oip, v1
from service.settings import ServiceSettings, get_settings
from service.telemetry import METRICS_CONTENT_TYPE, Telemetry

logger = logging.getLogger(__name__)

VIEWER_MODULE = "service.viewer"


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
        repository = ModelRepository(settings.model_repository, grid_shape=settings.grid_shape,
                                     device=settings.device, dtype=settings.dtype,
                                     execution_path=settings.execution_path, torch_threads=settings.torch_threads)
        await asyncio.to_thread(repository.load)
        await asyncio.to_thread(repository.warm_up, settings.warmup_runs)
        if settings.warmup_delay_s:
            await asyncio.sleep(settings.warmup_delay_s)
        for name in repository.refiner_names():
            path = repository.execution_path_of(name)
            if path is not None:
                state.telemetry.set_execution_path(name, path)
            vru = validated_vru_iou(repository.models[name].card)
            if vru is None:
                logger.warning("model %s: its card holds no validated VRU IoUs; no DW-VRU-IoU gauge", name)
            else:
                state.telemetry.set_validated_vru_iou(name, vru)
        batcher = Batcher(lambda key, payloads: run_pipeline_batch(repository, key, payloads),
                          max_batch_size=settings.max_batch_size, max_wait_s=settings.max_wait_ms / 1000.0,
                          queue_size=settings.queue_size, on_batch=state.telemetry.observe_batch)
        batcher.start()
        state.repository, state.batcher = repository, batcher
        state.ready = True
        logger.info("ready: refiners %s, bases %s from %s (%.1f s)", repository.refiner_names(),
                    repository.base_names(), repository.root, time.monotonic() - started)
    except asyncio.CancelledError:
        raise
    except Exception as exc:  # readiness reports it; liveness stays up so the error can be read
        state.load_error = f"{type(exc).__name__}: {exc}"
        logger.exception("loading the model repository failed")


def create_app(settings: ServiceSettings | None = None) -> FastAPI:
    """Build the app. ``settings=None`` reads :func:`service.settings.get_settings`."""
    settings = settings or get_settings()
    telemetry = Telemetry(max_batch_size=settings.max_batch_size)
    state = ServiceState(settings=settings, telemetry=telemetry, grid=Grid(tuple(settings.grid_shape)))

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        loader = asyncio.get_running_loop().create_task(_load_models(state), name="gssc-load-models")
        try:
            yield
        finally:
            if not loader.done():
                loader.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await loader
            if state.batcher is not None:
                await state.batcher.close(settings.drain_timeout_s)
            state.ready = False
            logger.info("shut down")

    app = FastAPI(title="gssc-serve", version="1", lifespan=lifespan,
                  description="LiDAR semantic scene completion with the S2D2 one-step refiner: REST, "
                              "the Open Inference Protocol v2 and Prometheus metrics.")
    app.state.service = state
    install_error_handlers(app)
    app.add_middleware(RequestCounter, telemetry=telemetry)
    app.include_router(health.router)
    app.include_router(v1.router)
    app.include_router(oip.router)

    @app.get("/metrics", tags=["telemetry"], summary="Prometheus metrics")
    async def metrics() -> Response:
        return Response(telemetry.render(), media_type=METRICS_CONTENT_TYPE)

    if importlib.util.find_spec(VIEWER_MODULE) is not None:
        app.include_router(importlib.import_module(VIEWER_MODULE).router)
    return app
