"""The gRPC health service (``grpc.health.v1``) of :mod:`service.grpc_server`: a ``Check`` made right
after the service became ready (before the status poll has run) already answers SERVING, a check after
the drain began NOT_SERVING, and after the graceful shutdown every status stays NOT_SERVING."""

from __future__ import annotations

import asyncio
from types import SimpleNamespace

from grpc_health.v1 import health_pb2

from service.dataplane import DataPlane
from service.grpc_server import SERVICE_NAME, ReadinessHealth

SERVING, NOT_SERVING = health_pb2.HealthCheckResponse.SERVING, health_pb2.HealthCheckResponse.NOT_SERVING


def test_check_answers_the_readiness_of_the_moment_without_waiting_for_the_poll():
    state = SimpleNamespace(shutting_down=False, load_error=None, ready=False)
    health = ReadinessHealth(DataPlane(state))

    async def check(service: str) -> int:
        return (await health.servicer.Check(health_pb2.HealthCheckRequest(service=service), None)).status

    async def scenario() -> list[list[int]]:
        await health._publish(False)  # as start() does, without the polling task: no poll ever runs here
        seen = [[await check(s) for s in ("", SERVICE_NAME)]]
        state.ready = True
        seen.append([await check(s) for s in ("", SERVICE_NAME)])
        state.shutting_down = True
        seen.append([await check(s) for s in ("", SERVICE_NAME)])
        state.shutting_down = False
        await health.servicer.enter_graceful_shutdown()
        seen.append([await check(s) for s in ("", SERVICE_NAME)])
        return seen

    assert asyncio.run(scenario()) == [
        [NOT_SERVING, NOT_SERVING],  # loading
        [SERVING, SERVING],  # ready: at once
        [NOT_SERVING, NOT_SERVING],  # draining
        [NOT_SERVING, NOT_SERVING],  # after the graceful shutdown, whatever the readiness says
    ]
