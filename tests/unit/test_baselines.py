"""Trivial baselines on hand-built grids: every expected value is worked out by hand here."""

from __future__ import annotations

import numpy as np
import pytest

from models.baselines import HeightBandRule, all_road, empty_base


def _sweep() -> np.ndarray:
    occ = np.zeros((4, 3, 5), dtype=bool)
    occ[0, 0, 0] = occ[1, 2, 0] = True  # two ground returns
    occ[2, 1, 2] = True  # one at layer 2
    occ[3, 0, 4] = True  # one at the top layer
    return occ


def test_all_road_labels_exactly_the_observed_voxels_road():
    out = all_road(_sweep())
    assert out.dtype == np.uint8
    assert out[0, 0, 0] == out[1, 2, 0] == out[2, 1, 2] == out[3, 0, 4] == 9
    assert (out > 0).sum() == 4


def test_empty_base_is_all_zero():
    e = empty_base((4, 3, 5))
    assert e.dtype == np.uint8 and e.shape == (4, 3, 5) and not e.any()


def test_height_bands_fit_the_majority_observed_class_per_layer():
    occ = _sweep()
    labels = np.zeros((4, 3, 5), dtype=np.uint8)
    labels[0, 0, 0], labels[1, 2, 0] = 9, 9  # layer 0: road, road
    labels[2, 1, 2] = 13  # layer 2: building
    labels[3, 0, 4] = 15  # layer 4: vegetation
    labels[0, 1, 1] = 1  # a car at layer 1 the sweep did not see: not counted
    occ2, labels2 = np.zeros_like(occ), np.zeros_like(labels)
    occ2[0, 0, 0] = True
    labels2[0, 0, 0] = 11  # a second scene: one sidewalk at layer 0
    occ2[1, 1, 3] = True
    labels2[1, 1, 3] = 255  # ignored
    rule = HeightBandRule.fit([(occ, labels), (occ2, labels2)])
    # layer 0: road 2 vs sidewalk 1 -> road; layer 1 unobserved -> nearest (0 and 2 tie: the lower, road);
    # layer 2 building; layer 3 unobserved (2 and 4 tie: the lower, building); layer 4 vegetation
    assert rule.classes == [9, 9, 13, 13, 15]
    out = rule(occ)
    assert out[0, 0, 0] == 9 and out[2, 1, 2] == 13 and out[3, 0, 4] == 15
    assert (out > 0).sum() == occ.sum(), "the rule fills nothing the sweep did not observe"
    assert HeightBandRule.from_dict(rule.to_dict()).classes == rule.classes


def test_height_bands_reject_bad_input():
    with pytest.raises(ValueError, match="occupied train ids"):
        HeightBandRule(classes=[0, 9])
    with pytest.raises(ValueError, match="layers"):
        HeightBandRule(classes=[9, 9])(np.zeros((2, 2, 3), bool))
    with pytest.raises(ValueError, match="no observed"):
        HeightBandRule.fit([(np.zeros((2, 2, 2), bool), np.zeros((2, 2, 2), np.uint8))])
