"""Health: liveness (the process answers) and readiness (models loaded and warmed up), on the
Kubernetes-style paths and the Open Inference Protocol's. Never behind the bearer token."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service.routes.deps import State

router = APIRouter(tags=["health"])


def _live() -> dict:
    return {"live": True}


def _ready(state) -> JSONResponse:
    if state.shutting_down:
        return JSONResponse({"ready": False, "error": "the service is shutting down"}, status_code=503)
    if state.load_error is not None:
        return JSONResponse(
            {"ready": False, "error": f"the model repository failed to load: {state.load_error}"}, status_code=503
        )
    if not state.ready:
        return JSONResponse(
            {"ready": False, "error": "the models are still loading and warming up"},
            status_code=503,
            headers={"Retry-After": "1"},
        )
    return JSONResponse({"ready": True})


@router.get("/livez", summary="Liveness")
@router.get("/v2/health/live", summary="Liveness (Open Inference Protocol)")
async def live() -> dict:
    return _live()


@router.get("/readyz", summary="Readiness: 503 until every model is loaded and warmed up")
@router.get("/v2/health/ready", summary="Readiness (Open Inference Protocol)")
async def ready(state: State) -> JSONResponse:
    return _ready(state)
