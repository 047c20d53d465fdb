"""The real-sample layer (models.realdata) against hand-built cases and brute-force references written here,
on tiny grids, and on the official frames of the sample."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from models import realdata
from models.semkitti import RAW_TO_TRAIN

# ---------------------------------------------------------------------------------------------
# Frames


def test_relative_transform_hand_built():
    # Tr: Velodyne (x forward, y left, z up) -> camera (x right, y down, z forward), no offset
    tr = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=float)
    p0 = np.eye(4)
    p1 = np.eye(4)
    p1[:3, 3] = [0.0, 0.0, 2.0]  # the camera moved 2 m forward (camera z) between the frames
    poses = np.stack([p0, p1])
    m = realdata.relative_transform(poses, tr, 0, 1)
    # a point 1 m ahead of the sensor in scan 1 is 3 m ahead in scan 0; scan 1's origin sits at x = 2 m
    assert np.allclose(realdata.transform_points(m, np.array([[1.0, 0.5, -0.25]])), [[3.0, 0.5, -0.25]])
    assert np.allclose(m[:3, 3], [2.0, 0.0, 0.0])
    # and back
    back = realdata.relative_transform(poses, tr, 1, 0)
    assert np.allclose(back @ m, np.eye(4))


def test_read_poses_and_calibration(tmp_path):
    (tmp_path / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 5 0 1 0 0 0 0 1 -1\n")
    poses = realdata.read_poses(tmp_path / "poses.txt")
    assert poses.shape == (2, 4, 4) and poses[1, 0, 3] == 5 and poses[1, 2, 3] == -1 and poses[1, 3, 3] == 1
    (tmp_path / "tr.tsv").write_text("# header\n00\t" + " ".join(["1", "0", "0", "0.5"] + ["0"] * 8) + "\n")
    assert realdata.read_velo_to_cam(tmp_path / "tr.tsv")["00"][0, 3] == 0.5
    (tmp_path / "bad.tsv").write_text("00 1 2 3\n")
    with pytest.raises(ValueError, match="12 numbers"):
        realdata.read_velo_to_cam(tmp_path / "bad.tsv")


# ---------------------------------------------------------------------------------------------
# Step 1 against a brute force


def _brute_accumulate(scans, shape, version):
    origin = np.array([0.0, -25.6, -2.0]) - (np.array([0, 0, 0.2]) if version == "v1.0" else 0)
    votes: dict[tuple, Counter] = {}
    for xyz, raw, m in scans:
        for p, r in zip(xyz, raw):
            dist = float(np.sqrt(np.sum(np.asarray(p, dtype=np.float64) ** 2)))
            if not 2.5 <= dist <= 70.0:
                continue
            q = m[:3, :3] @ np.asarray(p, dtype=np.float64) + m[:3, 3]
            v = tuple(int(np.floor(c)) for c in (np.float32(q) - origin) / 0.2)
            if all(0 <= v[a] < shape[a] for a in range(3)):
                votes.setdefault(v, Counter())[0 if int(r) in (0, 1) else int(r)] += 1
    out = np.zeros(shape, np.uint16)
    for v, c in votes.items():
        best = max(c.values())
        out[v] = min(k for k, n in c.items() if n == best)
    return out


@pytest.mark.parametrize("version", ["v1.1", "v1.0"])
def test_accumulate_matches_brute_force(version):
    rng = np.random.default_rng(0)
    shape = (8, 6, 5)
    raws = np.array([0, 1, 10, 40, 48, 50, 70, 72, 252])
    scans = []
    for s in range(3):
        n = 400
        xyz = np.stack(
            [rng.uniform(-0.5, 1.8, n), rng.uniform(-25.8, -24.3, n), rng.uniform(-2.3, -1.0, n)], axis=1
        ).astype(np.float32)
        xyz[:40] *= 0.01  # some points inside the 2.5 m minimum range
        raw = rng.choice(raws, n)
        m = np.eye(4)
        m[:3, 3] = [0.1 * s, 0.05 * s, 0.0]
        # the range window applies in the scan's own frame, the voxel after the move
        scans.append((xyz + np.array([3.0, 0.0, 0.0], np.float32) * (s == 2), raw, m))
    ours = realdata.accumulate(scans, version=version, grid_shape=shape)
    assert np.array_equal(ours, _brute_accumulate(scans, shape, version))
    assert (ours != 0).sum() > 10  # the case is not empty


# ---------------------------------------------------------------------------------------------
# Step 2 against a brute force: the segment sampled densely, voxels in the order met


def _brute_occluded(occ, start, sensor, self_occludes):
    if self_occludes and occ[start]:
        return True
    a = np.asarray(start, dtype=np.float64) + 0.5
    b = np.asarray(sensor, dtype=np.float64)
    s_vox = tuple(int(np.floor(c)) for c in b)
    ts = np.linspace(0.0, 1.0, 8001)[:, None]
    vox = np.floor(a + ts * (b - a)).astype(np.int64)
    change = np.ones(len(vox), bool)
    change[1:] = np.any(vox[1:] != vox[:-1], axis=1)
    for v in map(tuple, vox[change][1:]):  # the voxels in the order the segment meets them
        if v == s_vox:
            return False
        if any(v[i] < 0 or v[i] >= occ.shape[i] for i in range(3)):
            return False
        if occ[v]:
            return True
    return False


@pytest.mark.parametrize("self_occludes", [True, False])
def test_line_of_sight_matches_brute_force(self_occludes):
    rng = np.random.default_rng(1)
    shape = (7, 6, 5)
    occ = rng.random(shape) < 0.18
    sensors = np.array([[0.37, 3.21, 2.43], [5.61, 0.77, 4.29], [-2.13, 8.52, 1.67]])  # the last outside
    for s in range(len(sensors)):
        ours = realdata.occluded_from(occ, sensors[s : s + 1], self_occludes=self_occludes)
        brute = np.zeros(shape, bool)
        for idx in np.ndindex(shape):
            brute[idx] = _brute_occluded(occ, idx, sensors[s], self_occludes)
        assert np.array_equal(ours, brute), f"sensor {s}: {np.argwhere(ours != brute)[:5]}"
    # every position at once: occluded from all = the AND of each
    each = [realdata.occluded_from(occ, sensors[s : s + 1], self_occludes=self_occludes) for s in range(3)]
    assert np.array_equal(
        realdata.occluded_from(occ, sensors, self_occludes=self_occludes), np.logical_and.reduce(each)
    )
    assert 0 < np.logical_and.reduce(each).sum() < occ.size


def test_line_of_sight_hand_built():
    occ = np.zeros((5, 1, 1), bool)
    occ[2] = True  # a wall between voxel 4 and the sensor in voxel 0
    got = realdata.occluded_from(occ, np.array([[0.5, 0.5, 0.5]]), self_occludes=True)
    assert got[:, 0, 0].tolist() == [False, False, True, True, True]
    got = realdata.occluded_from(occ, np.array([[0.5, 0.5, 0.5]]), self_occludes=False)
    assert got[:, 0, 0].tolist() == [False, False, False, True, True]


# ---------------------------------------------------------------------------------------------
# Step 3 against a brute force


def _brute_fill(labels, occupied, unseen):
    out = labels.copy()
    x, y, z = labels.shape
    for i in range(x):
        for j in range(y):
            for k in range(z):
                if occupied[i, j, k]:
                    continue
                # the nearest occupied voxel above, every voxel from here up to it empty and unseen
                for up in range(k, z):
                    if occupied[i, j, up]:
                        out[i, j, k] = labels[i, j, up]
                        break
                    if not unseen[i, j, up]:
                        break
    return out


def test_fill_from_above_matches_brute_force():
    rng = np.random.default_rng(2)
    shape = (6, 5, 9)
    occupied = rng.random(shape) < 0.25
    labels = np.where(occupied, rng.choice([10, 40, 50, 70], shape), 0).astype(np.uint16)
    unseen = (rng.random(shape) < 0.7) & ~occupied
    ours, filled = realdata.fill_from_above(labels, occupied, unseen)
    brute = _brute_fill(labels, occupied, unseen)
    assert np.array_equal(ours, brute)
    assert np.array_equal(filled, (brute != labels))
    assert filled.sum() > 5


def test_build_from_raw_invalid_is_hidden_from_every_position():
    rng = np.random.default_rng(3)
    shape = (9, 7, 6)
    raw = np.where(rng.random(shape) < 0.15, 40, 0).astype(np.uint16)
    sensors = np.array([[0.43, 3.61, 2.37], [4.58, 3.27, 3.91]])  # off the voxel grid's planes
    out = realdata.build_from_raw(raw, sensors)
    occ = out["occupied"]
    expect_invalid = np.ones(shape, bool)
    for s in sensors:
        expect_invalid &= np.array(
            [_brute_occluded(occ, idx, s, False) for idx in np.ndindex(shape)], dtype=bool
        ).reshape(shape)
    assert np.array_equal(out["invalid"], expect_invalid & out["occluded"])  # own-occluded ⊇ invalid
    assert np.all(out["occluded"][occ])  # an occupied voxel occludes itself
    assert np.array_equal(out["labels"], RAW_TO_TRAIN[np.where(occ, 40, 0)])


# ---------------------------------------------------------------------------------------------
# The official frames


@pytest.fixture(scope="module")
def sample(real_data):
    root = real_data / "semantickitti_sample_v1.0"
    if not root.is_dir():
        raise RuntimeError(f"the real sample is missing at {root}")
    return root


def test_sweep_reproduces_official_bin(sample):
    (seq,) = realdata.open_sequences(["08"], sample)
    official = seq.official("000000", "v1.0")
    sweep = seq.input_sweep("000000", "v1.0")
    binary = official["bin"].astype(bool)
    assert (~sweep & binary).sum() == 0  # every official occupied voxel
    assert (sweep & ~binary).sum() <= 5  # SPEC §11: 1-5 extra voxels per frame
    # the v1.1 sweep is the v1.0 one shifted down
    assert np.array_equal(seq.input_sweep("000000"), realdata.v10_to_v11(sweep))


@pytest.mark.slow
def test_own_occlusion_agrees_with_official(sample):
    (seq,) = realdata.open_sequences(["08"], sample)
    row = realdata.occlusion_agreement(seq, "000000")
    # ten scans instead of the official seventy: fewer occupied voxels, so more is visible, but most
    # of the grid agrees, and nearly everything the official grid sees is seen here too
    assert row["agreement"] > 0.75, row
    assert row["official_visible_recall"] > 0.9, row
    assert row["visible"] >= row["official_visible"] - 0.02, row


def test_splits_are_disjoint_and_named():
    seqs = [s for v in realdata.SPLITS.values() for s in v]
    assert len(seqs) == len(set(seqs)) == 9
    assert realdata.SPLITS["heldout"] == ("08",) and realdata.SPLITS["val"] == ("09",)
    with pytest.raises(ValueError, match="unknown split"):
        realdata.open_sequences("test")


@pytest.mark.slow
def test_observed_surface_is_known(sample):
    """Every voxel the frame's own beams hit (its sweep) is in the known region, as the official .bin never
    meets the official .invalid: on a grazing road the line of sight from a voxel's centre crosses the next
    road voxels, so a known region from line of sight alone would drop the road."""
    (seq,) = realdata.open_sequences(["08"], sample)
    target = seq.build_target("000000")
    sweep = seq.input_sweep("000000")
    sweep[:, :, -1] = False  # the top v1.1 layer is unknown by construction
    assert target.known[sweep].mean() > 0.99
    occupied = (target.labels != 0) & (target.labels != 255)
    assert target.invalid[sweep].mean() > 0.5  # what line of sight alone says of the same voxels
    assert target.known[occupied].mean() > 0.2
