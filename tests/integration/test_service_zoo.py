"""The bundled deployment (models/zoo) as the service loads it by default: every model folder loads
(sha256 verified, strict weights), deployment.json names a base and a refiner that are among them, all
on the full grid, and /v1/models can describe each (no forward pass here: the e2e tests and
`gssc serve` run them)."""

from __future__ import annotations

import json

from models.semkitti import GRID_SHAPE
from service.repository import BUNDLED_REPOSITORY, DEPLOYMENT_FILE, ModelRepository, card_summary


def test_bundled_deployment_loads_with_its_named_defaults():
    deployment = json.loads((BUNDLED_REPOSITORY / DEPLOYMENT_FILE).read_text())
    repository = ModelRepository(None, grid_shape=GRID_SHAPE)
    repository.load()
    assert repository.root == BUNDLED_REPOSITORY
    assert repository.default_refiner in repository.refiner_names()
    assert repository.default_base in repository.base_names()
    folders = {m.directory.name: name for name, m in repository.models.items()}  # deployment.json may name folders
    assert repository.default_base == folders.get(deployment["base"], deployment["base"])
    assert repository.default_refiner == folders.get(deployment["refiner"], deployment["refiner"])
    for name, model in repository.models.items():
        assert tuple(model.card.grid) == GRID_SHAPE, name
        assert model.card.notes, f"{name}: the card must say what the weights are"
        summary = card_summary(model, default=name in (repository.default_base, repository.default_refiner))
        assert summary["name"] == name and summary["files"]


def test_auto_execution_path_uses_the_refiners_own_gate():
    # GSSC_EXECUTION_PATH=auto: the bundled refiner gets the path its stored fidelity gate allows
    # (gate.json beside its weights, when it has one), not the gate-less default of its config
    from models.backends.paths import select_default_path
    from models.fidelity import card_weights_sha256

    repository = ModelRepository(None, grid_shape=GRID_SHAPE, execution_path="auto")
    repository.load()
    refiner = repository.default_refiner
    loaded = repository.models[refiner]
    expected = select_default_path(
        "cpu", model=loaded.card.name, weights_sha256=card_weights_sha256(loaded.card), model_dir=loaded.directory
    )
    backend = repository.pipeline(refiner, repository.default_base).refiner  # compiled lazily, not run here
    assert expected != "eager" and backend.name.endswith(expected), (expected, backend.name)
