"""Realism of the synthetic sweeps against the real ones (ring profile, occupied fraction)."""

from __future__ import annotations

import numpy as np
import pytest

from models.synthesis.realism import compare, ring_index, ring_profile, v10_to_v11


def test_ring_index_uses_the_horizontal_distance_of_the_column_centre():
    rings = ring_index()
    # column (0, 128): centre (0.1 m, 0.1 m) -> ring 0; column (100, 128): 20.1 m -> ring 10
    assert rings[0, 128] == 0 and rings[100, 128] == 10
    # column (0, 0): centre (0.1, -25.5) m -> 25.5 m -> ring 12
    assert rings[0, 0] == 12


def test_ring_profile_counts_every_voxel_of_a_column():
    grid = np.zeros((256, 256, 32), bool)
    grid[100, 128, [0, 5, 9]] = True  # 3 voxels at 20.1 m
    grid[10, 128, 3] = True  # 2.1 m
    prof = ring_profile(grid)
    assert prof.shape == (26,) and prof[10] == 3 and prof[1] == 1 and prof.sum() == 4


def test_v10_grids_shift_down_one_voxel():
    g = np.zeros((256, 256, 32), bool)
    g[1, 2, 1] = g[3, 4, 31] = True
    s = v10_to_v11(g)
    assert s[1, 2, 0] and s[3, 4, 30] and s.sum() == 2


@pytest.mark.slow
def test_synthetic_sweeps_are_within_a_factor_2_of_real_up_to_40m(mini_root):
    report = compare(mini_root, scenes=16, seed=2, progress=False)
    assert len(report.real_keys) == 12
    # occupied fraction of one sweep: both around 0.5-0.7 % of the grid, within a factor of 2
    assert 0.5 <= report.synthetic_fraction.mean() / report.real_fraction.mean() <= 2.0
    # the training issue's criterion: every 2 m ring up to 40 m within a factor of 2 of the real mean
    rings = report.ring_edges_m[1:] <= 40.0
    ratio = report.ratio[rings][1:]  # ring 0-2 m is empty on both sides (the ego vehicle)
    assert report.real_mean[0] == 0 and report.synthetic_mean[0] == 0
    assert np.all((ratio >= 0.5) & (ratio <= 2.0)), np.round(report.ratio, 2)
