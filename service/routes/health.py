"""Health: liveness (the process answers) and readiness (models loaded and warmed up), on the
Kubernetes-style paths and the Open Inference Protocol's; readiness is the core's
(:meth:`service.dataplane.DataPlane.ready`). Never behind the bearer token."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service.routes.deps import Plane

router = APIRouter(tags=["health"])


@router.get("/livez", summary="Liveness")
@router.get("/v2/health/live", summary="Liveness (Open Inference Protocol)")
async def live() -> dict:
    return {"live": True}


@router.get("/readyz", summary="Readiness: 503 until every model is loaded and warmed up")
@router.get("/v2/health/ready", summary="Readiness (Open Inference Protocol)")
async def ready(plane: Plane) -> JSONResponse:
    ok, reason = plane.ready()
    if ok:
        return JSONResponse({"ready": True})
    headers = {"Retry-After": "1"} if plane.loading else None
    return JSONResponse({"ready": False, "error": reason}, status_code=503, headers=headers)
