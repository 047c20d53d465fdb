"""HALO (docs/method.md, "PS3 synthetic data"): the beam model's parameters, its invariants and
known-answer geometry."""

from __future__ import annotations

import numpy as np
import pytest

from models.synthesis.halo import KITTI_EGO_BOX_M, HaloConfig, beam_directions, render_sweep

SMALL = (64, 64, 32)
SMALL_ORIGIN = (0.0, 32.0, 10.0)
SPEC_CONFIG = HaloConfig(origin_voxel=SMALL_ORIGIN)


def test_beam_model_parameters_are_the_spec_ones():
    cfg = HaloConfig()
    assert len(cfg.elevations_deg) == 64
    assert min(cfg.elevations_deg) == -24.85 and max(cfg.elevations_deg) == 4.97
    assert cfg.elevations_deg[:4] == (-8.77, -8.36, 2.49, 2.98) and cfg.elevations_deg[-1] == -12.08
    assert cfg.num_azimuths == 2048 and cfg.azimuth_range_deg == (-90.0, 90.0)
    assert cfg.origin_voxel == (0.0, 128.0, 10.0)
    assert (cfg.step_m, cfg.max_range_m, cfg.max_returns, cfg.samples_per_return) == (0.05, 80.0, 2, 2)
    assert (cfg.sigma_range_m, cfg.sigma_angle_rad, cfg.skip_after_return_m) == (0.03, 0.002, 0.2)
    el, az = beam_directions(cfg)
    assert el.size == az.size == 64 * 2048
    assert np.isclose(az.min(), np.deg2rad(-90.0)) and az.max() < np.deg2rad(90.0)
    assert np.isclose(np.diff(np.unique(az)), np.deg2rad(180.0 / 2048)).all()


def _wall(x0: int, x1: int, ys=(8, 56), zs=(2, 30)) -> np.ndarray:
    grid = np.zeros(SMALL, dtype=bool)
    grid[x0:x1, ys[0] : ys[1], zs[0] : zs[1]] = True
    return grid


def _analytic_wall_hits(plane_x_m: float, ys=(8, 56), zs=(2, 30), margin: float = 0.0):
    """Brute-force reference: where each beam crosses the plane x = plane_x_m (voxel units).
    -> (hit [B] bool, t [B] range to the plane in m, y [B], z [B] voxel coordinates at the plane);
    ``margin`` (voxels) keeps only crossings that far inside the patch."""
    el, az = beam_directions(SPEC_CONFIG)
    forward = np.cos(el) * np.cos(az)
    ok = forward > 1e-6
    t = np.where(ok, plane_x_m / np.where(ok, forward, 1.0), np.inf)
    y = np.where(ok, SMALL_ORIGIN[1] + t * np.cos(el) * np.sin(az) / 0.2, -1.0)
    z = np.where(ok, SMALL_ORIGIN[2] + t * np.sin(el) / 0.2, -1.0)
    hit = ok & (y >= ys[0] + margin) & (y < ys[1] - margin) & (z >= zs[0] + margin) & (z < zs[1] - margin)
    return hit, t, y, z


def _returns_by_beam(res):
    """-> dict beam index -> sorted ranges (m)."""
    out: dict[int, list[float]] = {}
    for b, r in zip(res.return_beam.tolist(), res.returns[:, 2].astype(np.float64).tolist()):
        out.setdefault(b, []).append(r)
    return {k: sorted(v) for k, v in out.items()}


def test_a_single_wall_at_a_known_distance_is_hit_by_the_expected_beams():
    grid = _wall(40, 41)  # the voxel layer x = 8.0 .. 8.2 m
    res = render_sweep(grid, np.random.default_rng(0), SPEC_CONFIG)
    el, az = beam_directions(SPEC_CONFIG)
    hit, t, y, z = _analytic_wall_hits(8.0)
    inner, *_ = _analytic_wall_hits(8.0, margin=1.0)
    by_beam = _returns_by_beam(res)
    returned = np.zeros(el.size, dtype=bool)
    returned[res.return_beam] = True
    # every beam that crosses the face well inside the wall returns, and no beam that misses it does
    assert returned[inner].all()
    outer, *_ = _analytic_wall_hits(8.0, margin=-1.0)
    assert not returned[~outer].any()
    assert abs(int(returned.sum()) - int(hit.sum())) <= 0.01 * hit.sum()
    # the first return is the first 0.05 m step past the face: range in [t, t + 0.05)
    for b in np.nonzero(inner)[0][::7]:
        r1 = by_beam[int(b)][0]
        assert t[b] - 1e-4 <= r1 < t[b] + 0.05 + 1e-4
    # observed voxels: only the wall, and the voxels the beams cross the face in
    assert res.observed[:40].sum() == 0 and res.observed[41:].sum() == 0
    predicted = np.zeros(SMALL[1:], dtype=bool)
    predicted[np.floor(y[inner]).astype(int), np.floor(z[inner]).astype(int)] = True
    observed = res.observed[40]
    missed = predicted & ~observed
    assert missed.sum() <= 0.02 * predicted.sum(), f"{missed.sum()} of {predicted.sum()} predicted voxels unobserved"
    predicted_all = np.zeros(SMALL[1:], dtype=bool)
    predicted_all[np.floor(y[hit]).astype(int), np.floor(z[hit]).astype(int)] = True
    from scipy.ndimage import binary_dilation

    assert not (observed & ~binary_dilation(predicted_all, iterations=1)).any()


@pytest.mark.slow
def test_a_thick_wall_gives_two_returns_per_beam_at_least_the_skip_apart():
    grid = _wall(40, 45)  # 1 m thick
    res = render_sweep(grid, np.random.default_rng(1), SPEC_CONFIG)
    el, az = beam_directions(SPEC_CONFIG)
    inner, t, *_ = _analytic_wall_hits(8.0, margin=2.0)
    by_beam = _returns_by_beam(res)
    assert max(len(v) for v in by_beam.values()) == 2
    for b in np.nonzero(inner)[0]:
        ranges = by_beam[int(b)]
        assert len(ranges) == 2
        assert t[b] - 1e-4 <= ranges[0] < t[b] + 0.05 + 1e-4
        assert ranges[1] - ranges[0] >= 0.2 - 1e-6


def test_sweep_invariants_on_a_street_scene():
    from models.synthesis.scenes import generate_scene

    labels = generate_scene(np.random.default_rng(4))
    occupied = labels > 0
    res = render_sweep(occupied, np.random.default_rng(5))
    assert res.observed.sum() > 1000
    assert not (res.observed & ~occupied).any(), "X must be a subset of the occupied voxels"
    assert np.array_equal(res.missed, occupied & ~res.observed)  # the paper's V, a diagnostic
    assert not (res.missed & ~occupied).any(), "an empty voxel is never in V"
    assert not (res.observed & res.missed).any()
    assert (res.occluded >= res.observed).all(), "occluded must contain X"
    assert np.bincount(res.return_beam).max() <= 2


def test_jitter_is_seeded():
    grid = np.zeros((32, 32, 32), dtype=bool)
    grid[20:22] = True
    cfg = HaloConfig(origin_voxel=(0.0, 16.0, 10.0), max_range_m=8.0)
    a = render_sweep(grid, np.random.default_rng(7), cfg)
    b = render_sweep(grid, np.random.default_rng(7), cfg)
    c = render_sweep(grid, np.random.default_rng(8), cfg)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.observed, b.observed)
    assert not np.array_equal(a.points, c.points)


def test_empty_scene_has_no_returns_and_misses_nothing():
    res = render_sweep(np.zeros(SMALL, dtype=bool), np.random.default_rng(0), SPEC_CONFIG)
    assert res.returns.shape[0] == 0 and not res.observed.any() and not res.missed.any()
    # voxels right in front of the sensor are crossed by beams, so they are not occluded
    assert not res.occluded[1:5, 31:33, 9:11].all()


def test_the_ego_box_blocks_the_low_forward_beams():
    floor = np.zeros((32, 32, 32), dtype=bool)
    floor[:, :, 0] = True  # ground top at -1.8 m
    small = HaloConfig(origin_voxel=(0.0, 16.0, 10.0), max_range_m=8.0)
    bare = render_sweep(floor, np.random.default_rng(0), small)
    cfg = HaloConfig(origin_voxel=(0.0, 16.0, 10.0), max_range_m=8.0, ego_box_m=KITTI_EGO_BOX_M)
    blocked = render_sweep(floor, np.random.default_rng(0), cfg)

    def low_forward(res):
        el, az, _ = res.returns.T
        return ((np.abs(az) < 0.1) & (el < np.deg2rad(-22))).sum()

    assert low_forward(bare) > 0 and low_forward(blocked) == 0
    assert blocked.returns.shape[0] < bare.returns.shape[0]


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="bool"):
        render_sweep(np.zeros(SMALL, dtype=np.uint8), np.random.default_rng(0), SPEC_CONFIG)
    with pytest.raises(ValueError, match="outside the grid"):
        render_sweep(np.zeros(SMALL, dtype=bool), np.random.default_rng(0), HaloConfig(origin_voxel=(0, 300, 10)))


@pytest.mark.parametrize("revolution_azimuths", [None, 4096])
def test_the_ego_blocked_steps_are_the_brute_force_ones(revolution_azimuths):
    """Every beam's first march step inside the ego box equals a brute-force numpy scan of all steps
    (metres = direction per step x step x voxel edge, inside when every axis is in [low, high)), for the
    frame's HALO beams and a full turn at an arbitrary yaw."""
    from models.semkitti import VOXEL_SIZE_M
    from models.synthesis.halo import _ego_blocked_steps, _unit

    config = HaloConfig(ego_box_m=KITTI_EGO_BOX_M)
    el, az = beam_directions(config)
    if revolution_azimuths is not None:
        az = np.deg2rad(-180.0 + 360.0 * np.arange(revolution_azimuths) / revolution_azimuths)
        el = np.repeat(np.deg2rad(np.asarray(config.elevations_deg)), revolution_azimuths)
        az = np.tile(az, len(config.elevations_deg)) + 0.3
    step_vox = _unit(el, az) * (config.step_m / VOXEL_SIZE_M)
    box = np.asarray(KITTI_EGO_BOX_M, dtype=np.float64)
    steps = np.arange(1, int(np.ceil(np.linalg.norm(np.abs(box).max(axis=1)) / config.step_m)) + 1, dtype=np.float64)
    xyz_m = step_vox[:, None, :] * steps[None, :, None] * VOXEL_SIZE_M
    inside = np.all((xyz_m >= box[:, 0]) & (xyz_m < box[:, 1]), axis=-1)
    expected = np.where(inside.any(axis=1), steps[np.argmax(inside, axis=1)].astype(np.int64), np.iinfo(np.int64).max)
    got = _ego_blocked_steps(step_vox, np.zeros(3), config)
    assert inside.any(axis=1).sum() > 100  # the low forward beams meet the body
    np.testing.assert_array_equal(got, expected)
