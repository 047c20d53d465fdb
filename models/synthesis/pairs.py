"""Paired synthetic frames: a complete scene, the sweep HALO renders of it, and SemanticKITTI's masks.

The input ``.bin`` is the frame's own HALO sweep; ``.invalid`` the voxels no pose of a short drive
along the road reached (hit or passed through, occupied or empty); ``.occluded`` the voxels the
frame's own beams did not reach (:mod:`models.synthesis.drive`). The paper's V (occupied and missed by
this sweep) is kept only as the diagnostic ``ScenePair.missed``.

``GENERATOR_VERSION`` names what a pair is: any change that alters a pair's bytes bumps it, and
``gssc synth`` records it in ``synth.json`` (a root of another version is refused).

Seeding: scene ``index`` of seed ``seed`` draws from ``SeedSequence(seed, spawn_key=(index,))``, so it
does not depend on how many scenes are generated or in which order (``gssc synth --seed S`` scene i is
``generate_pair(S, index=i)``). That sequence spawns two streams: the scene layout and the HALO jitter.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from models.semkitti import GRID_SHAPE
from models.synthesis.drive import DriveConfig, Pose, drive_masks, drive_poses
from models.synthesis.halo import KITTI_EGO_BOX_M, HaloConfig, render_sweep
from models.synthesis.scenes import SceneConfig, generate_street

# v1: invalid = the paper's V, skip 0.20 m; v2: SemanticKITTI masks from a drive, HALO skip 0.25 m
GENERATOR_VERSION = "procedural-street-v2+halo-drive"


@dataclasses.dataclass
class ScenePair:
    """One synthetic frame. ``labels`` uint8 train ids [256, 256, 32] (the complete scene);
    ``occupancy`` bool [256, 256, 32] (the sweep, the ``voxels/*.bin`` input); ``invalid`` and
    ``occluded`` bool [256, 256, 32] (SemanticKITTI's meanings); ``missed`` bool (the paper's V,
    occupied and not in the sweep: a diagnostic, not a mask of the pair); ``poses`` the drive (the
    frame's pose first); ``points`` float32 [N, 4] (the sweep's points, remission 0);
    ``point_labels`` uint8 [N] the train id of the voxel each point marked."""

    labels: np.ndarray
    occupancy: np.ndarray
    invalid: np.ndarray
    occluded: np.ndarray
    points: np.ndarray
    point_labels: np.ndarray
    seed: int
    index: int
    missed: np.ndarray | None = None
    poses: list | None = None


def scene_seed_sequence(seed: int, index: int) -> np.random.SeedSequence:
    if int(seed) < 0 or int(index) < 0:
        raise ValueError(f"seed and index must be non-negative integers, got seed={seed}, index={index}")
    return np.random.SeedSequence(int(seed), spawn_key=(int(index),))


def generate_sweep(
    seed: int,
    index: int = 0,
    *,
    scene_config: SceneConfig | None = None,
    halo_config: HaloConfig = HaloConfig(ego_box_m=KITTI_EGO_BOX_M),
) -> tuple[np.ndarray, np.ndarray]:
    """(labels, sweep) of scene ``index`` of ``seed`` without the drive's masks: the same arrays as
    ``generate_pair(seed, index)``'s ``labels`` and ``occupancy`` (the drive draws no random numbers),
    at a third of the cost (for statistics over sweeps)."""
    scene_ss, halo_ss = scene_seed_sequence(seed, index).spawn(2)
    labels = generate_street(np.random.default_rng(scene_ss), scene_config).labels
    return labels, render_sweep(labels > 0, np.random.default_rng(halo_ss), halo_config).observed


def generate_pair(
    seed: int,
    index: int = 0,
    *,
    scene_config: SceneConfig | None = None,
    halo_config: HaloConfig = HaloConfig(ego_box_m=KITTI_EGO_BOX_M),
    drive_config: DriveConfig = DriveConfig(),
) -> ScenePair:
    """Generate scene ``index`` of ``seed``, render its sweep and the drive's masks -> :class:`ScenePair`."""
    scene_ss, halo_ss = scene_seed_sequence(seed, index).spawn(2)
    street = generate_street(np.random.default_rng(scene_ss), scene_config)
    labels = street.labels
    if labels.shape != GRID_SHAPE or labels.dtype != np.uint8:
        raise AssertionError(f"scene generator returned {labels.dtype} {labels.shape}")
    occupancy = labels > 0
    sweep = render_sweep(occupancy, np.random.default_rng(halo_ss), halo_config)
    frame_pose = Pose(origin=tuple(float(v) for v in halo_config.origin_voxel), yaw=0.0, revolution=False)
    later = drive_poses(labels, street.ego_y, street.ground_z, drive_config, frame_origin=halo_config.origin_voxel)
    masks = drive_masks(occupancy, sweep.observed, [frame_pose] + later, halo_config, drive_config)
    return ScenePair(
        labels=labels,
        occupancy=sweep.observed,
        invalid=masks.invalid,
        occluded=masks.occluded,
        missed=sweep.missed,
        poses=masks.poses,
        points=sweep.points,
        point_labels=labels.reshape(-1)[sweep.point_voxel],
        seed=int(seed),
        index=int(index),
    )
