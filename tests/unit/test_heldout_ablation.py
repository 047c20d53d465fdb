"""The ablation of `gssc heldout`: the same refiner at N = 1 on an all-empty base prediction."""

from __future__ import annotations

import numpy as np
import torch

from models.baselines import HeightBandRule, ablation_prediction, trivial_predictions
from models.pipeline import RefinementPipeline
from models.refiner import S2D2Denoiser


def test_the_ablation_runs_the_refiner_on_an_empty_base_and_its_empty_bev():
    torch.manual_seed(0)
    refiner = S2D2Denoiser("s2d2-tiny").eval()
    pipe = RefinementPipeline(refiner)
    rng = np.random.default_rng(0)
    occ = rng.random((32, 32, 16)) < 0.05
    base = np.where(rng.random((32, 32, 16)) < 0.3, 9, 0).astype(np.uint8)
    with torch.inference_mode():
        got = ablation_prediction(pipe, occ)
        by_hand = pipe(occupancy=occ, base_labels=np.zeros((32, 32, 16), np.uint8), steps=1, tta="none").labels
        with_base = pipe(occupancy=occ, base_labels=base, steps=1, tta="none").labels
    np.testing.assert_array_equal(got, by_hand)
    assert not np.array_equal(got, with_base), "the base must matter to the refiner, or this test tests nothing"


def test_trivial_predictions_are_the_two_rules_on_the_sweep():
    occ = np.zeros((2, 2, 3), bool)
    occ[0, 0, 0] = occ[1, 1, 2] = True
    preds = trivial_predictions(occ, HeightBandRule(classes=[9, 1, 13]))
    assert preds["trivial_all_road"][0, 0, 0] == 9 and preds["trivial_all_road"][1, 1, 2] == 9
    assert preds["trivial_height_bands"][0, 0, 0] == 9 and preds["trivial_height_bands"][1, 1, 2] == 13
    assert (preds["trivial_height_bands"] > 0).sum() == 2
    assert set(trivial_predictions(occ, None)) == {"trivial_all_road"}
