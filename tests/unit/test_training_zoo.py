"""The bundled default models: deployment.json names a base and a refiner that load (sha256 verified),
are trained (not the random initialisation) and carry held-out metrics with the data they came from (held-out
synthetic scenes, or the real sample's held-out sequence); a model trained on real scans says its licence."""

from __future__ import annotations

import json

import torch

from models.checkpoints import load_checkpoint
from models.deployment import DEPLOYMENT_FILE, ZOO_DIR, deployment_model_dir
from models.training.tasks import build_model


def test_deployment_names_loadable_trained_models():
    spec = json.loads((ZOO_DIR / DEPLOYMENT_FILE).read_text())
    assert set(spec) >= {"base", "refiner"}
    for kind in ("base", "refiner"):
        directory = deployment_model_dir(kind)
        model, card = load_checkpoint(directory, use_ema=True)
        assert card.kind == kind and card.name == spec[kind]
        assert card.parameter_count == sum(p.numel() for p in model.parameters())
        torch.manual_seed(0)
        fresh = build_model(card.architecture, card.config)
        trained = dict(model.named_parameters())
        moved = [n for n, p in fresh.named_parameters() if not torch.allclose(p, trained[n])]
        assert len(moved) > len(trained) // 2  # weights differ from an initialisation
        metrics = card.metrics
        assert "data" in metrics and ("generate_pair" in metrics["data"] or "semantickitti_sample" in metrics["data"])
        if "semantickitti_sample" in metrics["data"] or "real" in card.name:
            assert "non-commercial" in card.notes, card.name
        assert 0.0 <= metrics["miou"] <= 100.0 and len(metrics["per_class"]) == 19


def test_zoo_is_small_enough_to_ship():
    total = sum(p.stat().st_size for p in ZOO_DIR.rglob("*") if p.is_file())
    assert total < 20 * 1024 * 1024
