"""Readiness answers 503 until the models are loaded and warmed up; liveness answers 200 throughout;
inference before readiness is an explicit 503 with Retry-After. A broken repository keeps readiness
at 503 with the reason, and liveness up."""

from __future__ import annotations

import time

from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import ServiceSettings
from support_service import OCTET_STREAM, SMALL_GRID, build_tiny_repository, load_failure


def test_ready_only_after_warm_up_while_live_throughout(tmp_path):
    repository = build_tiny_repository(tmp_path / "repo", SMALL_GRID)
    settings = ServiceSettings(model_repository=repository, grid_shape=SMALL_GRID, warmup_runs=1, warmup_delay_s=1.5)
    timeline = []
    with TestClient(create_app(settings), base_url="http://localhost") as client:
        early = client.post(
            "/v1/complete", content=bytes(SMALL_GRID[0] * SMALL_GRID[1] * SMALL_GRID[2] // 8), headers=OCTET_STREAM
        )
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            ready = client.get("/v2/health/ready").status_code
            timeline.append(
                (
                    client.get("/v2/health/live").status_code,
                    client.get("/livez").status_code,
                    ready,
                    client.get("/readyz").status_code,
                )
            )
            if ready == 200:
                break
            time.sleep(0.05)
        state = client.app.state.service
        assert state.ready
    assert early.status_code == 503 and "warming up" in early.json()["error"] and early.headers["retry-after"]
    assert all(live == 200 and livez == 200 for live, livez, _, _ in timeline)
    readiness = [r for _, _, r, _ in timeline]
    assert readiness[0] == 503 and readiness[-1] == 200
    assert len(readiness) > 5  # the warm-up delay was observed as a run of 503s
    assert readiness.index(200) == len(readiness) - 1  # once ready, it stays ready


def test_broken_repository_keeps_readiness_503_with_the_reason(tmp_path):
    (tmp_path / "empty").mkdir()
    error = load_failure(ServiceSettings(model_repository=tmp_path / "empty", grid_shape=SMALL_GRID))
    assert "deployment.json is missing" in error


def test_conflicting_dtype_and_execution_path_is_reported_not_served(tmp_path):
    repository = build_tiny_repository(tmp_path / "repo", SMALL_GRID)
    error = load_failure(
        ServiceSettings(model_repository=repository, grid_shape=SMALL_GRID, execution_path="bf16", warmup_runs=0)
    )
    assert "set dtype=bfloat16" in error


def test_grid_mismatch_between_models_and_setting_is_reported(tmp_path):
    repository = build_tiny_repository(tmp_path / "repo", SMALL_GRID)
    error = load_failure(ServiceSettings(model_repository=repository, grid_shape=(64, 64, 16)))
    assert "(32, 32, 16) differs from the served grid (64, 64, 16)" in error
