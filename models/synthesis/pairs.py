"""Paired synthetic frames: a complete scene and the sweep HALO renders of it.

Seeding: scene ``index`` of seed ``seed`` draws from ``SeedSequence(seed, spawn_key=(index,))``, so it
does not depend on how many scenes are generated or in which order (``gssc synth --seed S`` scene i is
``generate_pair(S, index=i)``). That sequence spawns two streams: the scene layout and the HALO jitter.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from models.semkitti import GRID_SHAPE
from models.synthesis.halo import KITTI_EGO_BOX_M, HaloConfig, render_sweep
from models.synthesis.scenes import SceneConfig, generate_scene


@dataclasses.dataclass
class ScenePair:
    """One synthetic frame. ``labels`` uint8 train ids [256, 256, 32] (the complete scene);
    ``occupancy`` bool [256, 256, 32] (the sweep, the ``voxels/*.bin`` input); ``invalid`` and
    ``occluded`` bool [256, 256, 32]; ``points`` float32 [N, 4] (the sweep's points, remission 0);
    ``point_labels`` uint8 [N] the train id of the voxel each point marked."""

    labels: np.ndarray
    occupancy: np.ndarray
    invalid: np.ndarray
    occluded: np.ndarray
    points: np.ndarray
    point_labels: np.ndarray
    seed: int
    index: int


def scene_seed_sequence(seed: int, index: int) -> np.random.SeedSequence:
    if int(seed) < 0 or int(index) < 0:
        raise ValueError(f"seed and index must be non-negative integers, got seed={seed}, index={index}")
    return np.random.SeedSequence(int(seed), spawn_key=(int(index),))


def generate_pair(
    seed: int,
    index: int = 0,
    *,
    scene_config: SceneConfig | None = None,
    halo_config: HaloConfig = HaloConfig(ego_box_m=KITTI_EGO_BOX_M),
) -> ScenePair:
    """Generate scene ``index`` of ``seed`` and render its sweep -> :class:`ScenePair`."""
    scene_ss, halo_ss = scene_seed_sequence(seed, index).spawn(2)
    labels = generate_scene(np.random.default_rng(scene_ss), scene_config)
    if labels.shape != GRID_SHAPE or labels.dtype != np.uint8:
        raise AssertionError(f"scene generator returned {labels.dtype} {labels.shape}")
    sweep = render_sweep(labels > 0, np.random.default_rng(halo_ss), halo_config)
    return ScenePair(
        labels=labels,
        occupancy=sweep.observed,
        invalid=sweep.invalid,
        occluded=sweep.occluded,
        points=sweep.points,
        point_labels=labels.reshape(-1)[sweep.point_voxel],
        seed=int(seed),
        index=int(index),
    )
