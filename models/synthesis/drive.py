"""The scoring masks of a synthetic pair, SemanticKITTI's way: what a short drive reached.

SemanticKITTI's ``.invalid`` marks the voxels that no scan of the aggregated drive observed, hit or
passed through: what no ground truth can know. ``.occluded`` marks the voxels the frame's own scan
did not reach. A synthetic scene is known everywhere, so the pair reproduces those meanings by
casting rays from the frame's pose and from later poses along the road, as the dataset aggregates
the future scans of a drive:

- a *pose* is a sensor position in grid coordinates and a yaw (the car follows the ego lane of
  :class:`~models.synthesis.scenes.Street`, the sensor 1.8 m above the road as at the frame);
- a beam of a pose marches from the sensor in steps of ``HaloConfig.step_m``; every voxel a sample
  lands in is *reached*, up to and including the first occupied voxel (the return), after which
  the beam carries no further knowledge; a beam ends when it leaves the grid, passes the range limit
  or enters the recording car's body;
- the frame's pose casts the HALO beams (2048 azimuths over [-90°, +90°)); a later pose is a full
  revolution of the same 64 beams with 2048 azimuths over [-180°, +180°) (KITTI's HDL-64E gives about
  120,000 points per revolution, 64 x ~1,900), because from inside the grid the sensor sees behind it
  too;
- ``invalid`` = voxels reached by no pose and not marked by the sweep, occupied or empty;
  ``occluded`` = voxels the frame's own beams did not traverse as free space (so, as in the real
  files, ``occluded ⊇ bin ∪ invalid``); the input ``.bin`` is the frame's own HALO sweep.

The march is compiled with numba (one beam at a time, stopping at the first return), about half a
second per revolution of 131,072 beams on one core.
"""

from __future__ import annotations

import dataclasses

import numba
import numpy as np

from models.semkitti import SENSOR_VOXEL, VOXEL_SIZE_M
from models.synthesis.halo import KITTI_EGO_BOX_M, HaloConfig, _ego_blocked_steps, _unit, beam_directions

SENSOR_HEIGHT_VOX: float = SENSOR_VOXEL[2]  # the sensor's z at the frame, with the road layer at z = 0


@dataclasses.dataclass(frozen=True)
class DriveConfig:
    """The short drive whose scans decide ``.invalid``. ``offsets_m``: distances along x from the
    frame's sensor to each later pose (a pose past the grid, or one whose car would overlap an object,
    is skipped); ``revolution_azimuths``: beams per elevation of a later pose's full revolution;
    ``car_box_m``: the car's footprint around a later pose's sensor ((x0, x1), (y0, y1)) in metres in
    the pose's frame, which must be free of objects above the road for the pose to be driven."""

    offsets_m: tuple[float, ...] = (5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0, 45.0)
    revolution_azimuths: int = 2048
    car_box_m: tuple[tuple[float, float], tuple[float, float]] = ((-2.7, 1.8), (-0.9, 0.9))


@dataclasses.dataclass(frozen=True)
class Pose:
    """A sensor position in voxel coordinates (x, y, z: the same convention as
    ``HaloConfig.origin_voxel``) and its yaw in radians (0 = along +x)."""

    origin: tuple[float, float, float]
    yaw: float = 0.0
    revolution: bool = True  # a full turn (later poses); False: the frame's HALO azimuths


@numba.njit(cache=True, nogil=True)
def _march(occ, nx, ny, nz, ox, oy, oz, dirs, max_steps, blocked, reached, free):  # pragma: no cover - compiled
    for b in range(dirs.shape[0]):
        dx = dirs[b, 0]
        dy = dirs[b, 1]
        dz = dirs[b, 2]
        stop = min(max_steps, blocked[b] - 1)
        for s in range(1, stop + 1):
            px = ox + dx * s
            py = oy + dy * s
            pz = oz + dz * s
            if px < 0.0 or py < 0.0 or pz < 0.0 or px >= nx or py >= ny or pz >= nz:
                break  # a ray that leaves the box never comes back
            v = (int(px) * ny + int(py)) * nz + int(pz)
            reached[v] = True
            if occ[v]:
                break
            free[v] = True


def pose_directions(pose: Pose, config: HaloConfig, drive: DriveConfig) -> tuple[np.ndarray, np.ndarray]:
    """-> (unit directions [B, 3] in the grid frame, unit directions [B, 3] in the pose's frame)."""
    if pose.revolution:
        cfg = dataclasses.replace(config, num_azimuths=drive.revolution_azimuths, azimuth_range_deg=(-180.0, 180.0))
    else:
        cfg = config
    el, az = beam_directions(cfg)
    local = _unit(el, az)
    world = _unit(el, az + pose.yaw)
    return world, local


def reach(
    occupancy: np.ndarray,
    pose: Pose,
    config: HaloConfig = HaloConfig(ego_box_m=KITTI_EGO_BOX_M),
    drive: DriveConfig = DriveConfig(),
) -> tuple[np.ndarray, np.ndarray]:
    """Cast the beams of one pose -> (reached, free) bool grids of ``occupancy``'s shape: every voxel a
    sample landed in, and those of them the beam passed through as empty space."""
    occupancy = np.asarray(occupancy)
    if occupancy.ndim != 3 or occupancy.dtype != bool:
        raise ValueError(f"occupancy must be a bool [X, Y, Z] grid, got {occupancy.dtype} {occupancy.shape}")
    nx, ny, nz = (int(v) for v in occupancy.shape)
    origin = np.asarray(pose.origin, dtype=np.float64)
    if not np.all((origin >= 0) & (origin <= np.asarray(occupancy.shape))):
        raise ValueError(f"pose origin {tuple(origin)} lies outside the grid {occupancy.shape}")
    world, local = pose_directions(pose, config, drive)
    step = config.step_m / VOXEL_SIZE_M
    dirs = np.ascontiguousarray(world * step, dtype=np.float64)
    blocked = _ego_blocked_steps(local * step, origin, config)
    if blocked is None:
        blocked = np.full(dirs.shape[0], np.iinfo(np.int64).max, np.int64)
    max_steps = int(round(config.max_range_m / config.step_m))
    reached = np.zeros(occupancy.size, dtype=bool)
    free = np.zeros(occupancy.size, dtype=bool)
    _march(
        np.ascontiguousarray(occupancy).reshape(-1),
        nx,
        ny,
        nz,
        float(origin[0]),
        float(origin[1]),
        float(origin[2]),
        dirs,
        max_steps,
        np.ascontiguousarray(blocked, dtype=np.int64),
        reached,
        free,
    )
    return reached.reshape(occupancy.shape), free.reshape(occupancy.shape)


def drive_poses(
    labels: np.ndarray,
    ego_y: np.ndarray,
    ground_z: np.ndarray,
    drive: DriveConfig = DriveConfig(),
    frame_origin=SENSOR_VOXEL,
) -> list[Pose]:
    """The later poses of the drive along the ego lane (the frame's own pose not included).

    At distance d the sensor sits at x = d / 0.2 voxels, on the lane's centre line ``ego_y[x]``,
    as high above the road as at the frame (``ground_z[x] - ground_z[0]`` added to the frame's z),
    with the lane's heading as yaw. A pose is skipped when it lies past the grid or when an object
    (any class other than the ground classes) stands inside the car's footprint above the road."""
    from models.synthesis.scenes import GROUND_CLASSES

    nx, ny, nz = labels.shape
    poses: list[Pose] = []
    (bx0, bx1), (by0, by1) = drive.car_box_m
    for d in drive.offsets_m:
        x = frame_origin[0] + d / VOXEL_SIZE_M
        ix = int(np.floor(x))
        if not 0 <= ix < nx:
            continue
        y = float(ego_y[ix]) + (frame_origin[1] - float(ego_y[0]))
        z = float(frame_origin[2]) + float(ground_z[ix] - ground_z[0])
        lo, hi = max(ix - 1, 0), min(ix + 1, nx - 1)
        yaw = float(np.arctan2(float(ego_y[hi] - ego_y[lo]), float(hi - lo)))
        x0, x1 = int(np.floor(x + bx0 / VOXEL_SIZE_M)), int(np.ceil(x + bx1 / VOXEL_SIZE_M))
        y0, y1 = int(np.floor(y + by0 / VOXEL_SIZE_M)), int(np.ceil(y + by1 / VOXEL_SIZE_M))
        box = labels[max(x0, 0) : max(x1, 0), max(y0, 0) : max(y1, 0), : int(np.ceil(z)) + 1]
        if np.isin(box, (0,) + tuple(GROUND_CLASSES), invert=True).any():
            continue  # an object stands where the car would be: not driven here
        if not (0 <= y < ny and 0 <= z < nz):
            continue
        poses.append(Pose(origin=(x, y, z), yaw=yaw, revolution=True))
    return poses


@dataclasses.dataclass
class DriveMasks:
    """``invalid``, ``occluded``, ``reached`` (by any pose, or marked by the sweep) bool grids and
    the poses that were driven (the frame's first)."""

    invalid: np.ndarray
    occluded: np.ndarray
    reached: np.ndarray
    poses: list[Pose]


def drive_masks(
    occupancy: np.ndarray,
    observed: np.ndarray,
    poses: list[Pose],
    config: HaloConfig = HaloConfig(ego_box_m=KITTI_EGO_BOX_M),
    drive: DriveConfig = DriveConfig(),
) -> DriveMasks:
    """The masks of a pair. ``occupancy``: the complete scene (bool); ``observed``: the frame's sweep
    (``.bin``); ``poses``: the frame's pose first (``revolution=False``), then the later poses."""
    if not poses or poses[0].revolution:
        raise ValueError("the first pose must be the frame's own (revolution=False)")
    reached = np.asarray(observed, dtype=bool).copy()
    occluded = None
    for pose in poses:
        r, f = reach(occupancy, pose, config, drive)
        reached |= r
        if occluded is None:
            occluded = ~f
    return DriveMasks(invalid=~reached, occluded=occluded, reached=reached, poses=list(poses))
