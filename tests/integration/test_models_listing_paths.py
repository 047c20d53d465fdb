"""``GET /v1/models`` describes each card without the server's directory layout: an official checkpoint's
weights file shows as a path inside the model repository, and no absolute path of the server appears."""

from __future__ import annotations

import json

from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import ServiceSettings
from support_official import write_lmscnet
from support_service import FULL_GRID, MINIMAL_REFINER, build_tiny_repository, wait_until_ready


def test_models_shows_weights_paths_relative_to_the_repository(tmp_path):
    root = build_tiny_repository(tmp_path / "repo", FULL_GRID, refiner_overrides=MINIMAL_REFINER)
    write_lmscnet(root / "lmscnet-official" / "LMSCNet.pth")  # an official release as it ships
    settings = ServiceSettings(model_repository=root, grid_shape=FULL_GRID, warmup_runs=0, execution_path="eager")
    with TestClient(create_app(settings), base_url="http://localhost") as client:
        wait_until_ready(client)
        listing = client.get("/v1/models").json()
    by_name = {m["name"]: m for m in listing["models"]}
    assert by_name["lmscnet-official"]["provenance"]["weights"] == "lmscnet-official/LMSCNet.pth"
    assert str(tmp_path) not in json.dumps(listing)
