"""Point-level scoring on hand-placed points: each expected count is worked out by hand."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from models.point_eval import PointConfusion, labelled_scans, point_voxels

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "real" / "semantickitti_mini_v1.0"


def _xyz(i, j, k):
    """The centre of voxel (i, j, k) in metres (v1.1 convention)."""
    return [0.2 * i + 0.1, -25.6 + 0.2 * j + 0.1, -2.0 + 0.2 * k + 0.1]


def test_points_take_the_label_of_their_voxel_and_ignored_ids_are_not_scored():
    pred = np.zeros((256, 256, 32), np.uint8)
    pred[10, 20, 3] = 9  # road
    pred[11, 20, 3] = 1  # car
    pts = np.array(
        [
            _xyz(10, 20, 3),  # road point on a road voxel: TP road
            _xyz(10, 20, 3),  # car point on the road voxel: FP road, FN car
            _xyz(11, 20, 3),  # car on car: TP car
            _xyz(12, 20, 3),  # car on an empty voxel: FN car (prediction 0)
            _xyz(10, 20, 3),  # unlabelled (0): ignored
            _xyz(10, 20, 3),  # outlier (1): ignored
            _xyz(10, 20, 3),  # other-structure (52): maps to no class, ignored
            [60.0, 0.0, 0.0],  # outside the grid
        ],
        np.float32,
    )
    raw = np.array([40, 10, 252, 10, 0, 1, 52, 40], np.uint16)  # 252 moving-car -> car
    conf = PointConfusion()
    conf.add(pred, pts, raw)
    s = conf.scores()
    assert (conf.points_scored, conf.points_ignored, conf.points_outside) == (4, 3, 1)
    # road: TP 1, FP 1 (the car point), FN 0 -> 1/2; car: TP 1, FP 0, FN 2 -> 1/3
    assert s["per_class"]["road"] == pytest.approx(50.0)
    assert s["per_class"]["car"] == pytest.approx(100.0 / 3)
    assert s["per_class"]["building"] is None and s["present"] == ["car", "road"]
    assert s["miou"] == pytest.approx((50.0 + 100.0 / 3) / 2)
    assert s["accuracy"] == pytest.approx(50.0)


def test_the_v1_0_convention_lifts_a_point_one_voxel():
    pts = np.array([_xyz(5, 6, 7), _xyz(5, 6, 31)], np.float32)
    flat11, w11 = point_voxels(pts, "v1.1")
    flat10, w10 = point_voxels(pts, "v1.0")
    assert flat11.tolist() == [(5 * 256 + 6) * 32 + 7, (5 * 256 + 6) * 32 + 31]
    assert flat10.tolist() == [(5 * 256 + 6) * 32 + 8] and w10.tolist() == [0]  # z = 32 dropped


@pytest.mark.skipif(not REAL.is_dir(), reason="../shared/data/real is not present")
def test_the_real_scans_voxelise_onto_their_own_sweep():
    scans = labelled_scans(REAL, version="v1.0")
    assert sorted(s.key for s in scans) == ["00/000000", "00/000005", "08/000000", "08/000005"]
    for s in scans:
        # the labelled points in range lie in the occupied voxels of their frame's own .bin, but for
        # the 1-5 extra voxels a frame's voxelisation gives (docs/method.md, "Grid and files")
        flat, which = point_voxels(s.points, "v1.0")
        labelled = flat[s.semantic[which] != 0]
        outside = np.unique(labelled[~s.occupancy.reshape(-1)[labelled]])
        assert labelled.size > 50_000 and outside.size <= 5
