"""Procedural street scenes: determinism per seed, all 19 classes, plausible frequencies, layout."""

from __future__ import annotations

import numpy as np
import pytest

from models.semkitti import CLASS_NAMES, GRID_SHAPE
from models.synthesis import generate_pair, scene_seed_sequence
from models.synthesis.scenes import GROUND_CLASSES, generate_scene

# docs/method.md, "Label map": voxel class frequencies over the SemanticKITTI training set (train ids 0..19)
SPEC_FREQUENCIES = np.array(
    [
        5.41773033e9,
        1.57835390e7,
        1.25136e5,
        1.18809e5,
        6.46799e5,
        8.21951e5,
        2.62978e5,
        2.83696e5,
        2.0475e5,
        6.16887030e7,
        4.502961e6,
        4.4883650e7,
        2.269923e6,
        5.6840218e7,
        1.5719652e7,
        1.58442623e8,
        2.061623e6,
        3.6970522e7,
        1.151988e6,
        3.34146e5,
    ]
)


@pytest.fixture(scope="module")
def scenes() -> list[np.ndarray]:
    return [generate_scene(np.random.default_rng(scene_seed_sequence(11, i))) for i in range(24)]


def test_scene_is_a_uint8_train_id_grid(scenes):
    for labels in scenes[:3]:
        assert labels.shape == GRID_SHAPE and labels.dtype == np.uint8
        assert labels.max() <= 19


def test_same_seed_same_scene_and_different_seeds_differ():
    a = generate_scene(np.random.default_rng(scene_seed_sequence(5, 3)))
    b = generate_scene(np.random.default_rng(scene_seed_sequence(5, 3)))
    c = generate_scene(np.random.default_rng(scene_seed_sequence(5, 4)))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_every_one_of_the_19_classes_appears_over_a_few_scenes(scenes):
    present = set()
    for labels in scenes:
        present |= set(np.unique(labels).tolist())
    missing = [CLASS_NAMES[c] for c in range(1, 20) if c not in present]
    assert not missing, f"classes never generated: {missing}"


def test_class_histogram_is_close_to_the_spec_prior(scenes):
    counts = sum(np.bincount(s.ravel(), minlength=20) for s in scenes).astype(np.float64)
    p = SPEC_FREQUENCIES[1:] / SPEC_FREQUENCIES[1:].sum()
    q = counts[1:] / counts[1:].sum()
    m = 0.5 * (p + q)
    js = 0.5 * np.sum(p * np.log2(p / m)) + 0.5 * np.sum(q * np.log2(q / m))
    assert js < 0.1, f"Jensen-Shannon divergence to the training-set prior is {js:.3f}"
    # the common classes (>= 3 % of the occupied voxels in the prior) each within a factor of 3
    for c in np.nonzero(p >= 0.03)[0]:
        assert 1 / 3 <= q[c] / p[c] <= 3, f"{CLASS_NAMES[c + 1]}: {100 * q[c]:.2f} % vs SPEC {100 * p[c]:.2f} %"
    # about 95 % of the voxels are empty (docs/method.md, "Grid and files"): occupied fraction between 2 and 12 %
    occupied = np.array([(s > 0).mean() for s in scenes])
    assert np.all((occupied > 0.02) & (occupied < 0.12)), occupied


def test_the_sensor_stands_on_the_road_and_the_road_runs_ahead(scenes):
    for labels in scenes[:6]:
        for x in (0, 20, 40):  # the ego lane: road (not a median, kerb or building) 0, 4 and 8 m ahead
            ground = [c for c in labels[x, 128, :4].tolist() if c in GROUND_CLASSES]
            assert ground == [9], f"x={x}: ground {labels[x, 128, :4].tolist()} under the ego lane"
        # nothing stands within the ego vehicle's own space (2.4 m around the sensor)
        xs, ys = np.meshgrid(np.arange(12) + 0.5, np.arange(116, 140) + 0.5 - 128, indexing="ij")
        near = np.hypot(xs, ys) < 12
        things = ~np.isin(labels[:12, 116:140], (0,) + GROUND_CLASSES)
        assert not (things & near[:, :, None]).any()


def test_generate_pair_is_deterministic_and_index_addressed():
    a = generate_pair(3, 1)
    b = generate_pair(3, 1)
    for name in ("labels", "occupancy", "invalid", "occluded", "points"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.labels.dtype == np.uint8 and a.occupancy.dtype == bool


def test_bad_seed_is_rejected():
    with pytest.raises(ValueError, match="non-negative"):
        generate_pair(-1)


@pytest.mark.parametrize("trunk_height", [(12, 13), (20, 28)])
def test_tree_trunks_follow_the_configured_height_and_stand_on_the_ground(trunk_height):
    from models.synthesis.scenes import TRUNK, SceneConfig

    lo, hi = trunk_height
    labels = generate_scene(np.random.default_rng(scene_seed_sequence(11, 0)), SceneConfig(trunk_height=trunk_height))
    xs, ys = np.nonzero((labels == TRUNK).any(axis=2))
    assert xs.size > 0
    for x, y in zip(xs.tolist(), ys.tolist()):
        zs = np.nonzero(labels[x, y] == TRUNK)[0]
        z0 = int(zs[0])
        assert labels[x, y, z0 - 1] in GROUND_CLASSES, f"trunk at ({x}, {y}) does not stand on the ground"
        assert np.array_equal(zs, np.arange(z0, z0 + zs.size)), f"trunk at ({x}, {y}) has a gap"
        # the bare trunk is [lo, hi) voxels long and reaches up to 3 voxels into its crown (or the grid top)
        assert lo <= zs.size <= hi + 2 or z0 + zs.size == GRID_SHAPE[2], (x, y, zs.size)
