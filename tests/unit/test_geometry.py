"""Voxelisation against the official v1.0 files, the topmost BEV against a brute-force column scan,
and the D4 group (docs/method.md, "Grid and files", "D4 test-time augmentation")."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from models import geometry as g
from models import semkitti as sk

LABELLED_FRAMES = ["00/000000", "00/000005", "08/000000", "08/000005"]


@pytest.mark.parametrize("key", LABELLED_FRAMES)
def test_voxelising_real_scan_reproduces_official_v10_bin(mini_root, key):
    seq, fid = key.split("/")
    frame = sk.Frame(mini_root, seq, fid)
    scan = sk.read_scan(frame.scan_path)
    sem, _ = sk.read_point_labels(frame.point_label_path, num_points=scan.shape[0])
    official = sk.read_bits(frame.occupancy_path)
    ours = g.voxelize(scan, sem, version="v1.0")
    missing = int((official & ~ours).sum())
    extra = int((ours & ~official).sum())
    assert missing == 0, f"{key}: {missing} official voxels not reproduced"
    assert extra <= 5, f"{key}: {extra} extra voxels"
    # the uncorrected convention agrees with only a fraction of the voxels (README: 7-39 %)
    v11 = g.voxelize(scan, sem, version="v1.1")
    assert (v11 & official).sum() < 0.5 * official.sum()


def test_voxel_index_by_hand():
    pts = np.array(
        [
            [0.1, 0.1, 0.1, 0.0],  # -> (0, 128, 10): the sensor's voxel
            [51.1, -25.5, -1.9, 0.0],  # -> (255, 0, 0)
            [51.2, 0.0, 0.0, 0.0],  # x = 51.2 is outside
            [-0.01, 0.0, 0.0, 0.0],  # x < 0 is outside
            [10.0, 0.0, 4.3, 0.0],  # z voxel 31: inside in v1.1, shifted out in v1.0
        ],
        dtype=np.float32,
    )
    v11 = g.voxelize(pts)
    assert sorted(map(tuple, np.argwhere(v11))) == [(0, 128, 10), (50, 128, 31), (255, 0, 0)]
    v10 = g.voxelize(pts, version="v1.0")
    assert sorted(map(tuple, np.argwhere(v10))) == [(0, 128, 11), (255, 0, 1)]


def test_label_filter_and_v10_shift_relation():
    rng = np.random.default_rng(1)
    pts = np.stack([rng.uniform(-5, 60, 5000), rng.uniform(-30, 30, 5000), rng.uniform(-3, 5, 5000)], 1)
    labels = rng.choice([0, 40, 10], size=5000)
    v11 = g.voxelize(pts, labels)
    v10 = g.voxelize(pts, labels, version="v1.0")
    # v1.0 is v1.1 moved one voxel up, the top layer dropped
    np.testing.assert_array_equal(v10[:, :, 1:], v11[:, :, :-1])
    assert not v10[:, :, 0].any()
    # label 0 (unlabelled) points are dropped; without labels every point in range is kept
    np.testing.assert_array_equal(v11, g.voxelize(pts[labels != 0]))
    only_cars = g.voxelize(pts, labels, keep_label=lambda lab: lab == 10)
    np.testing.assert_array_equal(only_cars, g.voxelize(pts[labels == 10]))


def test_voxelize_errors():
    with pytest.raises(ValueError, match="z convention"):
        g.voxelize(np.zeros((1, 3)), version="v2")
    with pytest.raises(ValueError, match=r"\[N, >=3\]"):
        g.voxelize(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="3 labels for 4 points"):
        g.voxelize(np.zeros((4, 3)), np.zeros(3))


# --- BEV ------------------------------------------------------------------------------------------


def _bev_brute_force(labels: np.ndarray) -> np.ndarray:
    """For each column scan z from the top down; the first label > 0 wins, else 0."""
    out = np.zeros(labels.shape[:-1], dtype=labels.dtype)
    for idx in np.ndindex(*labels.shape[:-1]):
        for z in range(labels.shape[-1] - 1, -1, -1):
            if labels[idx + (z,)] > 0:
                out[idx] = labels[idx + (z,)]
                break
    return out


@pytest.mark.parametrize("shape", [(12, 10, 8), (2, 6, 6, 5)])
def test_bev_matches_brute_force_column_scan(shape):
    rng = np.random.default_rng(2)
    labels = (rng.integers(1, 20, shape) * (rng.random(shape) < 0.15)).astype(np.uint8)
    labels[0, 0, ...] = 0  # at least one empty column (or row of columns)
    expected = _bev_brute_force(labels)
    got = g.bev_topmost(labels)
    assert got.dtype == np.uint8 and got.shape == shape[:-1]
    np.testing.assert_array_equal(got, expected)
    got_t = g.bev_topmost(torch.from_numpy(labels))
    assert isinstance(got_t, torch.Tensor) and got_t.dtype == torch.uint8
    np.testing.assert_array_equal(got_t.numpy(), expected)


def test_bev_numpy_and_torch_identical_on_full_grid():
    rng = np.random.default_rng(3)
    labels = (rng.integers(0, 20, sk.GRID_SHAPE) * (rng.random(sk.GRID_SHAPE) < 0.05)).astype(np.int64)
    np.testing.assert_array_equal(g.bev_topmost(labels), g.bev_topmost(torch.from_numpy(labels)).numpy())


def test_bev_by_hand():
    col = np.zeros((1, 1, 32), dtype=np.uint8)
    col[0, 0, [0, 5, 20]] = [9, 1, 13]
    assert g.bev_topmost(col)[0, 0] == 13
    assert g.bev_topmost(np.zeros((2, 2, 4), dtype=np.uint8)).tolist() == [[0, 0], [0, 0]]


# --- D4 -------------------------------------------------------------------------------------------


def _as_np(x):
    return x.numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


@pytest.mark.parametrize(
    "spatial,shape", [("3d", (2, 3, 8, 8, 4)), ("3d", (8, 8, 4)), ("bev", (3, 8, 8)), ("bev", (8, 8))]
)
@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_every_element_followed_by_its_inverse_is_identity(spatial, shape, kind):
    rng = np.random.default_rng(4)
    x = rng.standard_normal(shape).astype(np.float32)
    xin = torch.from_numpy(x) if kind == "torch" else x
    for e in range(8):
        y = g.d4_apply(xin, e, spatial)
        assert type(y) is type(xin)
        np.testing.assert_array_equal(_as_np(g.d4_invert(y, e, spatial)), x)


def test_eight_distinct_elements_and_z_untouched():
    rng = np.random.default_rng(5)
    x = rng.standard_normal((8, 8, 4))
    images = [g.d4_apply(x, e) for e in range(8)]
    for a, b in itertools.combinations(range(8), 2):
        assert not np.array_equal(images[a], images[b]), (g.D4_NAMES[a], g.D4_NAMES[b])
    # the x-y plane is permuted, each column keeps its z order
    for e in range(8):
        np.testing.assert_array_equal(np.sort(images[e].reshape(-1, 4), axis=0), np.sort(x.reshape(-1, 4), axis=0))
        cols = {tuple(c) for c in x.reshape(-1, 4)}
        assert {tuple(c) for c in images[e].reshape(-1, 4)} == cols
    assert len(g.D4_NAMES) == 8


def test_elements_as_defined_in_spec():
    x = np.arange(3 * 3 * 2).reshape(3, 3, 2)
    np.testing.assert_array_equal(g.d4_apply(x, 1), x[::-1])  # flip x
    np.testing.assert_array_equal(g.d4_apply(x, 2), x[:, ::-1])  # flip y
    np.testing.assert_array_equal(g.d4_apply(x, 4), np.rot90(x, 1, axes=(0, 1)))  # rot90 in x-y
    np.testing.assert_array_equal(g.d4_apply(x, 7), np.rot90(x[::-1, ::-1], 1, axes=(0, 1)))


def test_bev_commutes_with_d4():
    """The BEV of a transformed grid is the transformed BEV (z is never flipped)."""
    rng = np.random.default_rng(6)
    labels = (rng.integers(1, 20, (8, 8, 6)) * (rng.random((8, 8, 6)) < 0.3)).astype(np.uint8)
    for e in range(8):
        np.testing.assert_array_equal(g.bev_topmost(g.d4_apply(labels, e)), g.d4_apply(g.bev_topmost(labels), e, "bev"))


def test_d4_numpy_and_torch_agree_and_errors():
    x = np.random.default_rng(7).standard_normal((2, 8, 8, 4)).astype(np.float32)
    for e in range(8):
        np.testing.assert_array_equal(g.d4_apply(torch.from_numpy(x), e).numpy(), g.d4_apply(x, e))
    assert g.d4_elements("none") == (0,) and g.d4_elements("d4") == tuple(range(8))
    assert g.d4_elements([0, 5]) == (0, 5)
    with pytest.raises(ValueError, match="0..7"):
        g.d4_apply(x, 8)
    with pytest.raises(ValueError, match="TTA mode"):
        g.d4_elements("d8")
    with pytest.raises(ValueError, match="spatial"):
        g.d4_apply(x, 1, "2d")
