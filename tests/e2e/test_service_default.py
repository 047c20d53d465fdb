"""The main job as the README starts it: a real uvicorn process on the bundled models/zoo with every
setting at its default, so the refiner runs on ``auto``: the fastest path its stored fidelity gate
(gate.json beside its weights, else models/configs/fidelity/<card name>.json) lets through, compiled at
warm-up, and the base on the
fastest path its gate record (gate.json beside its weights) passed. On a real sweep the served
labels agree with the eager float32 reference in this process at least as well as the gate demands
(>= 99.9 %, the fidelity gate's threshold: docs/performance.md), and a later-step request (the second
compiled graph) is answered."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest

from models.backends.paths import is_exact
from models.semkitti import GRID_SHAPE, read_bits
from service.repository import BUNDLED_REPOSITORY, DEPLOYMENT_FILE
from support_service import OCTET_STREAM, metric_value

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("bundled-zoo-compiled")]  # after the docs snippet: its kernels
TIMEOUT_S = 300
GATE_DIR = BUNDLED_REPOSITORY.parent / "configs" / "fidelity"
MIN_AGREEMENT = 0.999  # the gate's label-agreement threshold (models/fidelity.py)


@pytest.fixture(scope="module")
def default_service(start_service):
    return start_service(None, execution_path=None, torch_threads=2)


@pytest.fixture(scope="module")
def sweep(mini_root) -> np.ndarray:
    return read_bits(mini_root / "sequences" / "08" / "voxels" / "000000.bin")


def test_default_service_refines_on_a_gated_fast_path_with_the_references_labels(default_service, sweep):
    import torch

    from models.backends import TorchBackend
    from models.checkpoints import load_checkpoint
    from models.pipeline import RefinementPipeline
    from models.schedulers import DiffusionSchedule

    described = httpx.get(f"{default_service.url}/v1/models", timeout=30).json()
    refiner = next(m for m in described["models"] if m["name"] == described["default_refiner"])
    path = refiner["execution_path"]
    from models.fidelity import load_gate_results

    refiner_dir = BUNDLED_REPOSITORY / refiner["name"]
    gate = load_gate_results(refiner["name"], GATE_DIR, model_dir=refiner_dir)  # where the service reads it
    # a gated path, or an exact float32 one (the only kind auto takes on a CPU that emulates bfloat16)
    assert path != "eager" and (is_exact(path) or gate[path]["passed"]), (path, gate.get(path))
    assert f"runs on execution path {path}" in default_service.log()
    metrics = httpx.get(f"{default_service.url}/metrics", timeout=30).text
    assert metric_value(metrics, "gssc_refiner_execution_path", model=refiner["name"], path=path) == 1

    # the base runs on the fastest path its gate record (gate.json beside its weights) measured and passed
    from models.bases.gate import load_base_gate, weights_sha256_of
    from models.bases.paths import paths_for, select_base_path
    from models.checkpoints import load_checkpoint as load

    base_entry = next(m for m in described["models"] if m["name"] == described["default_base"])
    base_dir = BUNDLED_REPOSITORY / json.loads((BUNDLED_REPOSITORY / DEPLOYMENT_FILE).read_text())["base"]
    base_module, base_card = load(base_dir)
    record = load_base_gate(base_dir, weights_sha256_of(base_card))
    assert record, "the bundled base carries a gate record for its weights"
    assert base_entry["execution_path"] == select_base_path(record, paths_for(base_module)) != "eager"
    assert f"base {base_entry['name']} runs on execution path {base_entry['execution_path']}" in default_service.log()

    response = httpx.post(
        f"{default_service.url}/v1/complete",
        content=np.packbits(sweep.reshape(-1)).tobytes(),
        params={"outputs": "labels", "steps": 1},
        timeout=TIMEOUT_S,
        headers=OCTET_STREAM,
    )
    assert response.status_code == 200, response.text
    served = np.frombuffer(response.content, dtype=np.uint8).reshape(GRID_SHAPE)

    # the eager float32 reference, composed from the checkpoints in this process
    deployment = json.loads((BUNDLED_REPOSITORY / DEPLOYMENT_FILE).read_text())
    torch.set_num_threads(2)
    base, _ = load_checkpoint(BUNDLED_REPOSITORY / deployment["base"])
    module, card = load_checkpoint(BUNDLED_REPOSITORY / deployment["refiner"])
    reference = RefinementPipeline(TorchBackend(module), base, DiffusionSchedule.from_dict(card.schedule))(
        occupancy=sweep, steps=1
    ).labels
    assert (reference > 0).sum() > 10_000  # a real scene, not an empty grid
    agreement = float((served == reference).mean())
    assert agreement >= MIN_AGREEMENT, agreement

    later = httpx.post(
        f"{default_service.url}/v1/complete",
        content=np.packbits(sweep.reshape(-1)).tobytes(),
        params={"outputs": "labels", "steps": 2},
        timeout=TIMEOUT_S,
        headers=OCTET_STREAM,
    )
    assert later.status_code == 200, later.text
    assert len(later.content) == int(np.prod(GRID_SHAPE))
