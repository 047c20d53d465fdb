"""gssc heldout's statistics: the paired bootstrap over scenes and the per-scene confusion pooling."""

from __future__ import annotations

import numpy as np
import pytest

from models.heldout import markdown_tables, paired_bootstrap


def _scene(tp_road: int, fp_road: int, n_empty: int = 100) -> np.ndarray:
    conf = np.zeros((20, 20), dtype=np.int64)
    conf[0, 0] = n_empty
    conf[9, 9] = tp_road  # road predicted road
    conf[9, 0] = fp_road  # road predicted where the truth is empty
    return conf


def test_identical_models_give_a_zero_interval():
    scenes = np.stack([_scene(10, 2), _scene(5, 5), _scene(8, 1)])
    result = paired_bootstrap(scenes, scenes.copy(), resamples=200, seed=0)
    assert result["delta_miou"] == 0.0 and result["ci95"] == [0.0, 0.0]
    assert not result["excludes_zero"]


def test_point_estimate_pools_confusions_like_the_official_evaluator():
    base = np.stack([_scene(10, 10), _scene(10, 10)])
    refined = np.stack([_scene(10, 0), _scene(10, 10)])
    # pooled road IoU: base 20 / 40 = 0.5, refined 20 / 30; mIoU = IoU_road / 19 (18 absent classes count 0)
    want = (20 / 30 - 20 / 40) / 19 * 100
    result = paired_bootstrap(base, refined, resamples=100, seed=1)
    assert result["delta_miou"] == pytest.approx(want, rel=1e-9)
    assert result["ci95"][0] >= 0.0 and result["ci95"][1] <= (20 / 20 - 20 / 40) / 19 * 100 + 1e-9


def test_consistent_improvement_excludes_zero():
    rng = np.random.default_rng(0)
    base = np.stack([_scene(int(rng.integers(5, 15)), int(rng.integers(5, 10))) for _ in range(30)])
    refined = base.copy()
    refined[:, 9, 0] = base[:, 9, 0] // 2  # every scene loses half its false positives
    result = paired_bootstrap(base, refined, resamples=500, seed=2)
    assert result["delta_miou"] > 0 and result["excludes_zero"] and result["ci95"][0] > 0


def test_markdown_tables_list_every_variant_and_class():
    from models.metrics import SSCScores

    scores = SSCScores.from_confusion(_scene(10, 2), frames=1).to_dict()
    boot = {"delta_miou": 0.0, "ci95": [0.0, 0.0], "resamples": 10, "scenes": 1}
    out = {
        "base": scores,
        "refined_n1": scores,
        "refined_n1_empty_base": scores,
        "trivial_all_road": scores,
        "bootstrap": {"refined_n1_minus_base": boot, "refined_n1_minus_refined_n1_empty_base": boot},
    }
    text = markdown_tables(out)
    assert "| refined_n1 | 1 |" in text and "| traffic-sign |" in text and "| road |" in text
    assert "| refined_n1_empty_base | 1 |" in text and "| trivial_all_road | 1 |" in text
    assert "| refined_n1 − refined_n1_empty_base |" in text
