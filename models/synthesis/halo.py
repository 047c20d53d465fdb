"""HALO: the HDL-64E observation model that turns a complete scene into the sparse sweep
(docs/method.md, "PS3 synthetic data").

Beam model, exactly as docs/method.md, "PS3 synthetic data" gives it: 64 beams at the calibrated
elevations, 2048 azimuths evenly over [-90°, +90°), origin at grid coordinate (0, 128, 10) (0 m in the
LiDAR frame), march step 0.05 m, range limit 80 m, at most 2 returns per beam; a return is a newly hit
occupied voxel different from the previous return's voxel; after a return the beam skips 0.2 m and keeps
marching (Alg. 1 read exactly: t <- t + 0.2 m, then the loop adds one march step before the next lookup,
so the next candidate sample lies 0.25 m past the hit); each return gives 2 jittered samples (range sigma
0.03 m, angular sigma 0.002 rad on elevation and azimuth), and a sample marks its voxel only if that
voxel is occupied. Outputs: the sparse mask X (the sweep ``voxels/*.bin``), ``invalid = occupied & ~X``
and ``occluded``.

``occluded`` follows the SemanticKITTI meaning (not visible from the current viewpoint): every voxel
that no beam traversed as free space before its first return. Such voxels include every occupied
voxel, hence ``occluded ⊇ X``. A pair's scoring masks (``.invalid`` from a short drive, ``.occluded``)
come from :mod:`models.synthesis.drive`.

The march is vectorised over all beams, a block of steps at a time (numpy), so a full 256x256x32
scene renders in a few seconds on one core.
"""

from __future__ import annotations

import dataclasses

import numba
import numpy as np

from models.semkitti import SENSOR_VOXEL, VOXEL_SIZE_M

# degrees, laser-id order (docs/method.md, "PS3 synthetic data")
HDL64E_ELEVATIONS_DEG: tuple[float, ...] = (
    -8.77,
    -8.36,
    2.49,
    2.98,
    -7.78,
    -7.27,
    -10.86,
    -10.36,
    -6.86,
    -6.26,
    -9.82,
    -9.34,
    -2.59,
    -2.06,
    -5.67,
    -5.19,
    -1.59,
    -1.15,
    -4.71,
    -4.17,
    -0.57,
    -0.22,
    -3.71,
    -3.19,
    3.50,
    4.00,
    0.51,
    0.98,
    4.49,
    4.97,
    1.45,
    1.97,
    -22.73,
    -22.35,
    -11.51,
    -10.94,
    -21.89,
    -21.31,
    -24.85,
    -24.42,
    -20.86,
    -20.11,
    -23.86,
    -23.17,
    -16.56,
    -16.11,
    -19.58,
    -19.18,
    -15.70,
    -15.18,
    -18.72,
    -18.22,
    -14.60,
    -14.08,
    -17.77,
    -17.12,
    -10.55,
    -9.99,
    -13.41,
    -12.97,
    -9.62,
    -9.07,
    -12.42,
    -12.08,
)


@dataclasses.dataclass(frozen=True)
class HaloConfig:
    """Beam-model parameters (defaults: docs/method.md, "PS3 synthetic data")."""

    elevations_deg: tuple[float, ...] = HDL64E_ELEVATIONS_DEG
    num_azimuths: int = 2048
    azimuth_range_deg: tuple[float, float] = (-90.0, 90.0)
    origin_voxel: tuple[float, float, float] = SENSOR_VOXEL
    step_m: float = 0.05
    max_range_m: float = 80.0
    max_returns: int = 2
    samples_per_return: int = 2
    sigma_range_m: float = 0.03
    sigma_angle_rad: float = 0.002
    skip_after_return_m: float = 0.2
    steps_per_block: int = 32
    # The recording car itself, in metres in the LiDAR frame ((x0, x1), (y0, y1), (z0, z1)): a beam
    # that enters it stops without a return (real frames drop ego returns, labelled unlabelled, and
    # the ground it shadows is never seen). None = the bare model of docs/method.md, "PS3 synthetic data".
    ego_box_m: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] | None = None


# The forward blind sector of the real KITTI frames (about ±10° at 4 m in front of the sensor, where
# the hood blocks the lowest beams): a 1.2 m wide, 2.5 m long body up to 0.75 m below the sensor.
KITTI_EGO_BOX_M = ((0.0, 2.5), (-0.6, 0.6), (-2.0, -0.75))


@dataclasses.dataclass
class HaloResult:
    """One rendered sweep. Grids are bool ``grid_shape``; ``points`` float32 [N, 4] (x, y, z in metres
    in the LiDAR frame, remission 0) are the jittered samples that marked an occupied voxel;
    ``returns`` float32 [R, 3] (beam elevation rad, azimuth rad, range m) the returns before jitter,
    ``return_beam`` int64 [R] the index of each return's beam in :func:`beam_directions` order,
    ``point_voxel`` int64 [N] the flat index of the voxel each point marked."""

    observed: np.ndarray
    missed: np.ndarray
    occluded: np.ndarray
    points: np.ndarray
    returns: np.ndarray
    return_beam: np.ndarray
    point_voxel: np.ndarray


def beam_directions(config: HaloConfig = HaloConfig()) -> tuple[np.ndarray, np.ndarray]:
    """-> (elevation rad [B], azimuth rad [B]) for all B = 64 * 2048 beams (elevation-major)."""
    el = np.deg2rad(np.asarray(config.elevations_deg, dtype=np.float64))
    a0, a1 = config.azimuth_range_deg
    az = np.deg2rad(a0 + (a1 - a0) * np.arange(config.num_azimuths) / config.num_azimuths)
    el_b, az_b = np.meshgrid(el, az, indexing="ij")
    return el_b.ravel(), az_b.ravel()


def _unit(el: np.ndarray, az: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def _ego_blocked_steps(step_vox: np.ndarray, origin: np.ndarray, config: HaloConfig) -> np.ndarray | None:
    """First march step of each beam inside ``config.ego_box_m`` (a large value if never) or None.
    Step s of a beam lies at ``step_vox * s * VOXEL_SIZE_M`` metres from the sensor, inside when every
    axis is in ``[low, high)`` of the box."""
    if config.ego_box_m is None:
        return None
    box = np.ascontiguousarray(config.ego_box_m, dtype=np.float64)
    reach_m = float(np.linalg.norm(np.abs(box).max(axis=1)))
    n_steps = int(np.ceil(reach_m / config.step_m))
    out = np.full(step_vox.shape[0], np.iinfo(np.int64).max, np.int64)
    _first_inside(np.ascontiguousarray(step_vox, dtype=np.float64), n_steps, float(VOXEL_SIZE_M), box, out)
    return out


@numba.njit(cache=True, nogil=True)
def _first_inside(step_vox, n_steps, voxel_m, box, out):  # pragma: no cover - compiled
    for b in range(step_vox.shape[0]):
        for j in range(1, n_steps + 1):
            s = float(j)
            inside = True
            for a in range(3):
                m = step_vox[b, a] * s * voxel_m  # the product's order of the numpy reference in the tests
                if not (m >= box[a, 0] and m < box[a, 1]):
                    inside = False
                    break
            if inside:
                out[b] = j
                break


def render_sweep(
    occupancy: np.ndarray,
    rng: np.random.Generator,
    config: HaloConfig = HaloConfig(),
) -> HaloResult:
    """Render the sweep of a complete scene.

    occupancy: bool ``[X, Y, Z]`` (any grid; voxel edge 0.2 m, sensor at ``config.origin_voxel``).
    rng: draws the sample jitter (the only randomness). Returns a :class:`HaloResult`.
    """
    occupancy = np.asarray(occupancy)
    if occupancy.ndim != 3 or occupancy.dtype != bool:
        raise ValueError(f"occupancy must be a bool [X, Y, Z] grid, got {occupancy.dtype} {occupancy.shape}")
    shape = np.asarray(occupancy.shape, dtype=np.int64)
    nx, ny, nz = (int(v) for v in occupancy.shape)
    strides = np.array([ny * nz, nz, 1], dtype=np.int64)
    occ_flat = occupancy.reshape(-1)
    origin = np.asarray(config.origin_voxel, dtype=np.float64)
    if not np.all((origin >= 0) & (origin <= shape)):
        raise ValueError(f"origin voxel {tuple(origin)} lies outside the grid {tuple(shape)}")

    el, az = beam_directions(config)
    # direction in voxel units per march step
    step_vox = (_unit(el, az) * (config.step_m / VOXEL_SIZE_M)).astype(np.float64)
    n_beams = el.size
    max_steps = int(round(config.max_range_m / config.step_m))
    # the first step allowed to return after a hit at step h: h + skip + 1 (0.25 m past the hit)
    resume_steps = int(round(config.skip_after_return_m / config.step_m)) + 1

    n_ret = np.zeros(n_beams, np.int64)
    last_vox = np.full(n_beams, -1, np.int64)
    skip_until = np.zeros(n_beams, np.int64)  # first step allowed to return
    ret_beam: list[np.ndarray] = []
    ret_step: list[np.ndarray] = []
    free_seen = np.zeros(occ_flat.size, dtype=bool)

    blocked_step = _ego_blocked_steps(step_vox, origin, config)
    active = np.arange(n_beams)
    k = config.steps_per_block
    for s0 in range(1, max_steps + 1, k):
        if active.size == 0:
            break
        steps = np.arange(s0, min(s0 + k, max_steps + 1), dtype=np.int64)  # [K]
        st = steps.astype(np.float32)[None, :]
        sv = step_vox[active].astype(np.float32)
        px = np.float32(origin[0]) + sv[:, 0:1] * st  # [A, K] voxel coordinates
        py = np.float32(origin[1]) + sv[:, 1:2] * st
        pz = np.float32(origin[2]) + sv[:, 2:3] * st
        inb = (px >= 0) & (px < nx) & (py >= 0) & (py < ny) & (pz >= 0) & (pz < nz)
        # in bounds the coordinates are non-negative, so truncation is floor
        vid = (px.astype(np.int64) * ny + py.astype(np.int64)) * nz + pz.astype(np.int64)
        if blocked_step is not None:  # samples at or past the ego body do not exist
            inb &= steps[None, :] < blocked_step[active, None]
        vid[~inb] = -1
        occ = inb & occ_flat[np.maximum(vid, 0)]
        # beams without a return yet: every sample before the first return is free space
        first_cand = occ & (vid != last_vox[active, None]) & (steps[None, :] >= skip_until[active, None])
        for _ in range(config.max_returns):
            has = first_cand.any(axis=1) & (n_ret[active] < config.max_returns)
            kk = np.argmax(first_cand, axis=1)
            if _ == 0:
                fresh = n_ret[active] == 0
                before = np.where(has, kk, steps.size)[:, None] > np.arange(steps.size)[None, :]
                seen = before & inb & fresh[:, None]
                free_seen[vid[seen]] = True
            if not has.any():
                break
            rows = np.nonzero(has)[0]
            beams = active[rows]
            hit_step = steps[kk[rows]]
            hit_vox = vid[rows, kk[rows]]
            ret_beam.append(beams)
            ret_step.append(hit_step)
            n_ret[beams] += 1
            last_vox[beams] = hit_vox
            skip_until[beams] = hit_step + resume_steps
            # look for the next return of these beams inside the same block
            first_cand = first_cand.copy()
            first_cand[rows] &= (vid[rows] != hit_vox[:, None]) & (steps[None, :] >= (hit_step + resume_steps)[:, None])
            first_cand[~has] = False
        # keep beams that can still return and have not left the grid (a ray leaves a box for good)
        still_inside = inb[:, -1]
        keep = (n_ret[active] < config.max_returns) & still_inside
        active = active[keep]

    beams = np.concatenate(ret_beam) if ret_beam else np.zeros(0, np.int64)
    ranges = (np.concatenate(ret_step) if ret_step else np.zeros(0, np.int64)) * config.step_m
    # jittered samples: samples_per_return per return
    m = config.samples_per_return
    b_rep = np.repeat(beams, m)
    r = np.repeat(ranges, m) + rng.normal(0.0, config.sigma_range_m, b_rep.size)
    e = el[b_rep] + rng.normal(0.0, config.sigma_angle_rad, b_rep.size)
    a = az[b_rep] + rng.normal(0.0, config.sigma_angle_rad, b_rep.size)
    xyz_m = _unit(e, a) * r[:, None]
    sidx = np.floor(origin + xyz_m / VOXEL_SIZE_M).astype(np.int64)
    inb = np.all((sidx >= 0) & (sidx < shape), axis=-1)
    svid = sidx[inb] @ strides
    hit = occ_flat[svid]
    observed = np.zeros(occ_flat.size, dtype=bool)
    observed[svid[hit]] = True
    pts = xyz_m[inb][hit].astype(np.float32)
    points = np.concatenate([pts, np.zeros((pts.shape[0], 1), np.float32)], axis=1)

    observed = observed.reshape(occupancy.shape)
    missed = occupancy & ~observed
    occluded = ~free_seen.reshape(occupancy.shape)
    returns = np.stack([el[beams], az[beams], ranges], axis=1).astype(np.float32)
    return HaloResult(
        observed=observed,
        missed=missed,
        occluded=occluded,
        points=points,
        returns=returns,
        return_beam=beams,
        point_voxel=svid[hit],
    )
