"""Helpers shared by the service tests (integration and e2e): a tiny model repository.

The models here have RANDOM weights: they exercise the real loading, pipeline and HTTP paths, they
are not trained models and their outputs mean nothing. Their cards say so in ``notes``. The
fixture card of the refiner carries the per-class VRU IoUs of the paper's Table VIII (S2D2;
docs/method.md, "Metrics (DW-IoU)") under ``metrics``, labelled as fixture values, so the DW-VRU-IoU
telemetry has numbers to work with.
"""

from __future__ import annotations

import contextlib
import json
import socket
from pathlib import Path
from typing import NamedTuple

import numpy as np

from models.semkitti import CLASS_NAMES

SMALL_GRID = (32, 32, 16)
FULL_GRID = (256, 256, 32)
BASE_NAME = "lmscnet-test"
REFINER_NAME = "s2d2-test"
# Table VIII of the paper (docs/method.md, "Metrics (DW-IoU)"): S2D2 N=1 per-class VRU IoUs, percent.
FIXTURE_VRU_IOU_PERCENT = {"person": 23.2, "bicyclist": 23.3, "motorcyclist": 12.4}
RANDOM_WEIGHTS_NOTE = "random weights for tests; not a trained model"
# The narrowest S2D2 the config allows (about 10k parameters): same topology, so the full grid stays
# affordable on a shared 2-core CPU in the e2e tests.
MINIMAL_REFINER = {
    "base_channels": 2,
    "channel_mult": [1, 1, 1, 1],
    "time_emb_dim": 4,
    "num_groups": 1,
    "num_mid_blocks": 0,
    "lidar_channels": [1, 1, 1, 1, 1],
    "lidar_out_channels": 1,
}


def build_tiny_repository(
    root: Path,
    grid: tuple[int, int, int] = SMALL_GRID,
    *,
    seed: int = 0,
    refiner_preset: str = "s2d2-tiny",
    refiner_overrides: dict | None = None,
) -> Path:
    """Write a model repository (LMSCNet-SS base + S2D2 refiner of ``refiner_preset`` with
    ``refiner_overrides``, random weights) under ``root``; ``deployment.json`` names both."""
    import torch

    import models.bases  # noqa: F401  registers the base architectures
    import models.refiner  # noqa: F401  registers the refiner architecture
    from models.checkpoints import ModelCard, build_architecture, save_checkpoint
    from models.refiner import REFINER_CONFIGS

    torch.manual_seed(seed)
    root = Path(root)
    base_config = {"num_classes": 20, "grid": list(grid), "single_scale": True}
    base = build_architecture("lmscnet", base_config)
    save_checkpoint(
        root / BASE_NAME,
        base,
        ModelCard(
            name=BASE_NAME,
            kind="base",
            architecture="lmscnet",
            config=base_config,
            grid=grid,
            class_names=list(CLASS_NAMES),
            notes=RANDOM_WEIGHTS_NOTE,
        ),
    )
    refiner_config = REFINER_CONFIGS.get(refiner_preset).replace(**(refiner_overrides or {})).to_dict()
    refiner = build_architecture("s2d2", refiner_config)
    per_class = {name: 0.0 for name in CLASS_NAMES[1:]}
    per_class.update(FIXTURE_VRU_IOU_PERCENT)
    save_checkpoint(
        root / REFINER_NAME,
        refiner,
        ModelCard(
            name=REFINER_NAME,
            kind="refiner",
            architecture="s2d2",
            config=refiner_config,
            grid=grid,
            class_names=list(CLASS_NAMES),
            schedule={"num_timesteps": 100, "beta_start": 1e-4, "beta_end": 0.1},
            metrics={
                "per_class": per_class,
                "data": "fixture values (the paper's Table VIII), not measured on these weights",
            },
            notes=RANDOM_WEIGHTS_NOTE,
        ),
    )
    (root / "deployment.json").write_text(json.dumps({"base": BASE_NAME, "refiner": REFINER_NAME}) + "\n")
    return root


def load_failure(settings) -> str:
    """Start the app on ``settings``, wait until loading has failed, check liveness stays up; the
    readiness error."""
    import time

    from fastapi.testclient import TestClient

    from service.app import create_app

    with TestClient(create_app(settings), base_url="http://localhost") as client:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and "failed" not in client.get("/readyz").text:
            time.sleep(0.05)
        response = client.get("/readyz")
        assert response.status_code == 503
        assert client.get("/livez").status_code == 200
        assert client.get("/v1/models").status_code == 503
        return response.json()["error"]


def answer_of(sock: socket.socket) -> tuple[int, dict, dict]:
    """(status, headers, JSON body) of the one answer on ``sock``, read until the server closes it."""
    data = b""
    while chunk := sock.recv(1 << 16):
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = dict(line.lower().split(": ", 1) for line in lines[1:])
    return int(lines[0].split()[1]), headers, json.loads(body)


def free_port() -> int:
    """A TCP port free on the loopback now (for a listener a test starts)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@contextlib.contextmanager
def in_process_service(repository_dir: Path, *, grpc: bool = False, **settings):
    """The app in-process on a tiny small-grid repository written to ``repository_dir`` (FastAPI
    TestClient, lifespan included, ready); ``grpc=True``: its gRPC frontend on a free port too."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import ServiceSettings

    values = {"model_repository": build_tiny_repository(repository_dir, SMALL_GRID), "grid_shape": SMALL_GRID}
    if grpc:
        values["grpc_port"] = free_port()
    with TestClient(create_app(ServiceSettings(**values, **settings)), base_url="http://localhost") as http:
        wait_until_ready(http)
        yield http


def sparse_occupancy(grid: tuple[int, int, int], fraction: float = 0.02, seed: int = 0) -> np.ndarray:
    """A random bool occupancy ``grid`` for small-grid tests (real sweeps are full-grid)."""
    rng = np.random.default_rng(seed)
    return rng.random(grid) < fraction


def wait_until_ready(client, timeout_s: float = 120.0) -> None:
    """Poll ``/readyz`` of an in-process ``TestClient`` until 200 (raises with the last answer)."""
    import time

    deadline = time.monotonic() + timeout_s
    response = None
    while time.monotonic() < deadline:
        response = client.get("/readyz")
        if response.status_code == 200:
            return
        if "failed to load" in response.text:
            break
        time.sleep(0.05)
    raise AssertionError(
        f"the app did not become ready: {response.status_code if response else None} "
        f"{response.text if response else ''}"
    )


def error_of(response, status: int) -> str:
    """The ``{"error": ...}`` message of a JSON error answer with ``status`` (asserted)."""
    assert response.status_code == status, (response.status_code, response.text[:500])
    assert response.headers["content-type"].startswith("application/json")
    message = response.json()["error"]
    assert isinstance(message, str) and message
    return message


def metric_value(text: str, name: str, **labels) -> float:
    """The value of one sample in a Prometheus text exposition (0.0 when absent)."""
    from prometheus_client.parser import text_string_to_metric_families

    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == name and all(sample.labels.get(k) == str(v) for k, v in labels.items()):
                return float(sample.value)
    return 0.0


OCTET_STREAM = {"Content-Type": "application/octet-stream"}
"""The headers of a binary body: a body without ``Content-Type`` is 415 (a browser's ``no-cors``
fetch sends none), so every binary POST names its type."""


class Priced(NamedTuple):
    """The seconds a server measured after warm-up: one correction step of one view, one view's
    conditioning (prepared once a view, before its first step), one base forward."""

    step: float
    conditioning: float
    base: float

    def request(self, steps: int, views: int = 1) -> float:
        """The price of a request of ``steps`` steps over ``views`` TTA views (ComputeBudget.price)."""
        return self.base + views * (self.conditioning + steps * self.step)


def priced_seconds(log: str) -> Priced:
    """The step, conditioning and base seconds a server measured after warm-up, from its log line
    ``priced <refiner>: <ms> ms a refiner step, <ms> ms a view's conditioning, <base> base <ms> ms``
    (service.app.measure_costs)."""
    import re

    found = re.search(
        r"priced \S+: ([\d.]+) ms a refiner step, ([\d.]+) ms a view's conditioning, \S+ base ([\d.]+) ms", log
    )
    assert found, f"no 'priced' line in the server log:\n{log[-2000:]}"
    return Priced(*(float(found.group(i)) / 1000 for i in (1, 2, 3)))
