"""The scoring protocol of synthetic pairs: SemanticKITTI's `.invalid` / `.occluded` from a short drive.

The oracles are independent of the code under test: a plain-Python ray walk written here from the
rule's words, the official scoring semantics (completion IoU of a copied sweep), and Alg. 1's skip
distance worked out by hand for one beam."""

from __future__ import annotations

import math

import numpy as np
import pytest

from models.metrics import SSCConfusion
from models.semkitti import train_to_raw
from models.synthesis.drive import DriveConfig, Pose, drive_masks
from models.synthesis.halo import HaloConfig, render_sweep

TINY = (20, 16, 8)
TINY_CONFIG = HaloConfig(
    elevations_deg=(-25.0, -12.0, -4.0, 0.0, 3.0),
    num_azimuths=24,
    origin_voxel=(0.0, 8.0, 4.0),
    max_range_m=6.0,
    ego_box_m=None,
)
TINY_DRIVE = DriveConfig(revolution_azimuths=40)


def _tiny_scene() -> np.ndarray:
    occ = np.zeros(TINY, dtype=bool)
    occ[:, :, 0] = True  # the ground layer
    occ[6:8, 3:6, 1:5] = True  # a box left of the path
    occ[12, 9:14, 1:7] = True  # a wall on the right
    occ[15:17, 7:9, 1:3] = True  # a low object ahead
    return occ


def _brute_reached(occ: np.ndarray, origin, yaw: float, elevations, azimuths_deg) -> np.ndarray:
    """Every voxel a 0.05 m sample of some beam lands in, up to and including its first occupied
    voxel; a beam ends outside the grid or past the range limit. Plain Python, float64."""
    nx, ny, nz = occ.shape
    out = np.zeros_like(occ)
    step = 0.05 / 0.2
    max_steps = round(TINY_CONFIG.max_range_m / 0.05)
    for el_deg in elevations:
        el = math.radians(el_deg)
        for az_deg in azimuths_deg:
            az = math.radians(az_deg) + yaw
            d = (math.cos(el) * math.cos(az) * step, math.cos(el) * math.sin(az) * step, math.sin(el) * step)
            for s in range(1, max_steps + 1):
                p = [origin[i] + d[i] * s for i in range(3)]
                if not all(0.0 <= p[i] < occ.shape[i] for i in range(3)):
                    break
                v = tuple(math.floor(c) for c in p)
                out[v] = True
                if occ[v]:
                    break
    return out


def test_invalid_is_what_no_pose_of_the_drive_reached_by_a_brute_force_ray_walk():
    occ = _tiny_scene()
    rng = np.random.default_rng(3)
    observed = occ & (rng.random(TINY) < 0.05)  # stands in for the frame's sweep
    poses = [
        Pose((0.0, 8.0, 4.0), 0.0, revolution=False),
        Pose((9.0, 8.0, 4.0), 0.1, True),
        Pose((14.5, 7.5, 4.0), -0.2, True),
    ]
    masks = drive_masks(occ, observed, poses, TINY_CONFIG, TINY_DRIVE)

    frame_az = [-90.0 + 180.0 * k / 24 for k in range(24)]
    rev_az = [-180.0 + 360.0 * k / 40 for k in range(40)]
    reached = observed.copy()
    reached |= _brute_reached(occ, poses[0].origin, 0.0, TINY_CONFIG.elevations_deg, frame_az)
    for p in poses[1:]:
        reached |= _brute_reached(occ, p.origin, p.yaw, TINY_CONFIG.elevations_deg, rev_az)
    assert 0.2 < reached.mean() < 0.9, "the tiny drive should reach part of the volume, not all or nothing"
    np.testing.assert_array_equal(masks.invalid, ~reached)
    # occupied and empty voxels alike can be invalid; the sweep never is
    assert (masks.invalid & occ).any() and (masks.invalid & ~occ).any()
    assert not (masks.invalid & observed).any()
    # occluded: not passed through as free space by the frame's own beams, so it holds bin and invalid
    assert (masks.occluded >= (observed | masks.invalid)).all()
    frame_only = observed | _brute_reached(occ, poses[0].origin, 0.0, TINY_CONFIG.elevations_deg, frame_az)
    assert (masks.occluded >= ~frame_only).all()


def test_the_next_candidate_after_a_return_lies_0_25_m_past_the_hit():
    # one horizontal beam along +x through a solid block from x-voxel 5 on (1.0 m)
    occ = np.zeros((16, 3, 3), dtype=bool)
    occ[5:12, 1, 1] = True
    cfg = HaloConfig(
        elevations_deg=(0.0,),
        num_azimuths=1,
        azimuth_range_deg=(0.0, 1.0),
        origin_voxel=(0.0, 1.5, 1.5),
        max_range_m=3.0,
        sigma_range_m=0.0,
        sigma_angle_rad=0.0,
    )
    res = render_sweep(occ, np.random.default_rng(0), cfg)
    ranges = sorted(res.returns[:, 2].astype(np.float64).tolist())
    # first sample in voxel 5: step 20 (1.00 m); Alg. 1: t <- t + 0.2 m, then + 0.05 m before the
    # next lookup -> step 25 (1.25 m, voxel 6); a 0.20 m skip would give step 24 (1.20 m)
    assert ranges == pytest.approx([1.00, 1.25], abs=1e-6)


@pytest.mark.slow
def test_copying_the_input_scores_at_most_60_percent_completion_iou_on_16_fresh_scenes():
    from models.synthesis.pairs import generate_pair

    conf = SSCConfusion()
    for i in range(16):
        pair = generate_pair(4242, i)
        assert not (pair.occupancy & pair.invalid).any(), f"scene {i}: input and .invalid overlap"
        assert (pair.occluded >= (pair.occupancy | pair.invalid)).all()
        copy = np.where(pair.occupancy, pair.labels, 0).astype(np.uint8)  # the input, with its true classes
        conf.add_raw(train_to_raw(copy), train_to_raw(pair.labels), pair.invalid)
    m = conf.matrix
    iou_completion = m[1:, 1:].sum() / (m.sum() - m[0, 0])
    # occluded but reachable voxels are scored: a copied sweep completes nothing
    assert iou_completion <= 0.60, f"copying the input scored {100 * iou_completion:.1f} % completion IoU"
    assert m[1:, 1:].sum() > 0


def test_generate_sweep_is_the_pairs_scene_and_sweep():
    from models.synthesis.pairs import generate_pair, generate_sweep

    labels, sweep = generate_sweep(77, 5)
    pair = generate_pair(77, 5)
    assert np.array_equal(labels, pair.labels) and np.array_equal(sweep, pair.occupancy)
