"""Every training config shipped in models/configs/train/ parses strictly (unknown keys raise), names
a registered architecture whose config builds, and its loss section is accepted by its task: a typo
in a shipped recipe fails here, not an hour into a run."""

from __future__ import annotations

from pathlib import Path

import pytest

from models.training.config import load_config
from models.training.tasks import build_model, make_task

CONFIG_DIR = Path(__file__).resolve().parents[2] / "models" / "configs" / "train"
CONFIGS = sorted(CONFIG_DIR.glob("*.yaml"))


def test_the_shipped_recipes_are_there():
    names = {p.stem for p in CONFIGS}
    assert {"demo_base_lmscnet", "demo_refiner_s2d2", "paper_refiner_s2d2", "cpu_refiner_s2d2_full"} <= names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_shipped_training_config_builds(path):
    cfg = load_config(path)
    assert cfg.name and cfg.data.sources
    model = build_model(cfg.model.architecture, cfg.model.config)
    assert sum(p.numel() for p in model.parameters()) > 0
    make_task(cfg.task, cfg.loss, vars(cfg.schedule))  # raises on an unknown loss key


def test_the_cpu_full_size_recipe_is_the_full_size_network():
    # the official headline refiner: 233 parameters, 34,714,724 elements (../shared/reference/gssc_s2d2_state_dict.md)
    cfg = load_config(CONFIG_DIR / "cpu_refiner_s2d2_full.yaml")
    model = build_model(cfg.model.architecture, cfg.model.config)
    assert sum(p.numel() for p in model.parameters()) == 34_714_724
