"""PS³ scene filters: occupancy, structure, gravity, Jensen–Shannon, keep the lowest half."""

from __future__ import annotations

import numpy as np

from models.semkitti import CLASS_VOXEL_COUNTS
from models.synthesis.filters import (
    FilterVerdict,
    gravity_consistent,
    has_structure,
    js_divergence,
    judge,
    occupancy_ratio,
    select_scenes,
)
from models.synthesis.scenes import generate_scene

ROAD, SIDEWALK, BUILDING, CAR, VEGETATION, TRUNK = 9, 11, 13, 1, 15, 16


def test_js_divergence_matches_a_hand_computation():
    prior = np.zeros(20)
    prior[1], prior[2] = 1.0, 1.0  # q = (1/2, 1/2)
    hist = np.zeros(20)
    hist[1] = 5.0  # p = (1, 0)
    # m = (3/4, 1/4); JS = 1/2 [1 log2(4/3)] + 1/2 [1/2 log2(2/3) + 1/2 log2(2)]
    expected = 0.5 * np.log2(4 / 3) + 0.5 * (0.5 * np.log2(2 / 3) + 0.5)
    assert np.isclose(js_divergence(hist, prior), expected)
    assert js_divergence(prior, prior) == 0.0
    disjoint = np.zeros(20)
    disjoint[3] = 1
    assert np.isclose(js_divergence(disjoint, prior), 1.0)  # base 2: disjoint supports give 1


def test_occupancy_and_structure():
    labels = np.zeros((10, 10, 10), np.uint8)
    labels[:, :, 0] = ROAD
    assert occupancy_ratio(labels) == 0.1
    assert not has_structure(labels)  # road alone
    labels[0, 0, 1] = BUILDING
    assert has_structure(labels)
    no_road = np.where(labels == ROAD, SIDEWALK, labels).astype(np.uint8)
    assert not has_structure(no_road)


def test_gravity_accepts_standing_objects_and_rejects_floating_or_buried_ones():
    labels = np.zeros((20, 20, 16), np.uint8)
    labels[:, :, 0] = ROAD
    labels[5:9, 5:7, 1:4] = CAR  # on the road
    labels[12, 12, 1:6] = TRUNK  # trunk with a canopy attached above
    labels[10:15, 10:15, 6:9] = VEGETATION
    assert gravity_consistent(labels)
    floating = labels.copy()
    floating[2:6, 14:18, 8:11] = CAR  # 48 voxels in the air
    assert not gravity_consistent(floating)
    buried = labels.copy()
    buried[6, 6, 5] = ROAD  # ground above the car
    assert not gravity_consistent(buried)


def test_select_keeps_the_lowest_divergence_half_of_the_passing_scenes():
    v = [
        FilterVerdict(0.05, True, True, 0.30),
        FilterVerdict(0.05, True, True, 0.10),
        FilterVerdict(0.01, True, True, 0.05),  # too sparse
        FilterVerdict(0.05, False, True, 0.05),  # no structure
        FilterVerdict(0.05, True, False, 0.05),  # floating objects
        FilterVerdict(0.05, True, True, 0.40),  # above tau
        FilterVerdict(0.05, True, True, 0.20),
        FilterVerdict(0.05, True, True, 0.15),
    ]
    assert select_scenes(v) == [1, 7]  # passing: 0.10, 0.15, 0.20, 0.30 -> the lowest half
    assert select_scenes([v[2]]) == []


def test_generated_street_scenes_pass_the_filter():
    for i in range(4):
        verdict = judge(generate_scene(np.random.default_rng(100 + i)), CLASS_VOXEL_COUNTS)
        assert verdict.passes(), verdict
