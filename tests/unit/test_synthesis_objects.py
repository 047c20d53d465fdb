"""Rare-class object bank (cc3d components) and pasting under the constraints of docs/method.md,
"PS3 synthetic data"."""

from __future__ import annotations

import numpy as np
import pytest

from models.synthesis.objects import (
    RARE_CLASSES,
    ObjectBank,
    ObjectInstance,
    build_bank,
    can_paste,
    extract_instances,
    paste_rare_objects,
    real_label_grids,
    voxelise_labelled_scan,
)

ROAD, PARKING, SIDEWALK, BUILDING, PERSON, TRUCK, BICYCLE = 9, 10, 11, 13, 6, 4, 2


def test_the_visiting_order_is_the_spec_rare_class_list():
    assert RARE_CLASSES == (2, 3, 4, 5, 6, 7, 8, 16)


def test_components_use_26_connectivity_and_the_5_to_10000_size_window():
    labels = np.zeros((60, 60, 20), np.uint8)
    labels[2:4, 2:4, 2:4] = PERSON  # 8 voxels
    labels[4, 4, 4] = PERSON  # touches the cube only at a corner: same component under 26-connectivity
    labels[20, 20, 5:9] = PERSON  # 4 voxels: below the minimum of 5
    labels[10:32, 10:32, 0:20] = TRUCK  # 9,680 voxels: inside the window
    labels[0:60, 40:60, 0:20] = BICYCLE  # 24,000 voxels: above the maximum
    inst = extract_instances(labels, "t")
    sizes = sorted((i.cls, i.voxels) for i in inst)
    assert sizes == [(TRUCK, 9680), (PERSON, 9)]
    person = next(i for i in inst if i.cls == PERSON)
    assert person.mask.shape == (3, 3, 3)


def test_voxelising_a_labelled_scan_takes_the_majority_class():
    pts = np.array([[1.01, 0.01, 0.01, 0], [1.05, 0.05, 0.05, 0], [1.1, 0.1, 0.1, 0], [5.0, 0.0, 0.0, 0]], np.float32)
    sem = np.array([30, 30, 10, 0], np.uint16)  # person, person, car, unlabelled
    grid = voxelise_labelled_scan(pts, sem)
    assert grid[5, 128, 10] == PERSON
    assert grid[25, 128, 10] == 0
    assert (grid > 0).sum() == 1


def test_the_bank_from_the_real_labelled_scans_holds_persons_and_trunks(real_data):
    grids = real_label_grids(real_data / "semantickitti_mini_v1.0")
    assert len(grids) == 4
    bank = build_bank(grids)
    counts = bank.counts()
    assert counts.get(16, 0) > 0 and counts.get(PERSON, 0) > 0
    for insts in bank.instances.values():
        for i in insts:
            assert 5 <= i.voxels <= 10_000


def test_bank_round_trips_through_a_file(tmp_path):
    bank = ObjectBank()
    rng = np.random.default_rng(0)
    bank.add(ObjectInstance(PERSON, rng.random((3, 2, 7)) < 0.5, "a"))
    bank.add(ObjectInstance(TRUCK, np.ones((9, 4, 5), bool), "b"))
    bank.save(tmp_path / "bank.npz")
    back = ObjectBank.load(tmp_path / "bank.npz")
    assert back.counts() == bank.counts()
    assert np.array_equal(back.instances[PERSON][0].mask, bank.instances[PERSON][0].mask)


def _street() -> np.ndarray:
    labels = np.zeros((64, 64, 16), np.uint8)
    labels[:, 20:40, 0] = ROAD
    labels[:, 40:44, 0] = PARKING
    labels[:, 44:, 0:2] = SIDEWALK
    labels[:, 50:, 2:10] = BUILDING
    return labels


def test_can_paste_enforces_fit_no_overwrite_and_drivable_support():
    labels = _street()
    box = np.ones((2, 2, 3), bool)
    assert can_paste(labels, box, 10, 25, 1)  # on the road
    assert can_paste(labels, box, 10, 41, 1)  # on parking
    assert not can_paste(labels, box, 10, 46, 2)  # on the sidewalk: not drivable
    assert not can_paste(labels, box, 10, 25, 2)  # floating one voxel above the road
    assert not can_paste(labels, box, 63, 25, 1)  # leaves the grid in x
    assert not can_paste(labels, box, 10, 25, 14)  # leaves the grid in z
    labels[11, 26, 2] = BUILDING
    assert not can_paste(labels, box, 10, 25, 1)  # would overwrite another class


def test_paste_reaches_the_minimum_counts_in_order_under_the_shared_budget():
    labels = _street()
    bank = ObjectBank()
    bank.add(ObjectInstance(PERSON, np.ones((2, 2, 8), bool), "p"))  # 32 voxels
    bank.add(ObjectInstance(TRUCK, np.ones((10, 5, 6), bool), "t"))  # 300 voxels
    out, report = paste_rare_objects(
        labels, bank, np.random.default_rng(3), {TRUCK: 600, PERSON: 64}, budget_voxels=10_000
    )
    assert (out == TRUCK).sum() >= 600 and (out == PERSON).sum() >= 64
    assert report.voxels[TRUCK] == (out == TRUCK).sum() and report.voxels[PERSON] == (out == PERSON).sum()
    # nothing that was there changed, and every pasted voxel was empty before
    changed = out != labels
    assert (labels[changed] == 0).all()
    # every pasted object stands on road or parking: the lowest pasted voxel of each column has drivable ground below
    for cls in (TRUCK, PERSON):
        xs, ys, zs = np.nonzero(out == cls)
        for x, y in set(zip(xs.tolist(), ys.tolist())):
            z0 = zs[(xs == x) & (ys == y)].min()
            assert out[x, y, z0 - 1] in (ROAD, PARKING, cls)
    # a tight budget stops the later class: trucks come before persons in the fixed order
    out2, report2 = paste_rare_objects(
        labels, bank, np.random.default_rng(3), {TRUCK: 600, PERSON: 64}, budget_voxels=620
    )
    assert report2.voxels[TRUCK] == 600 and report2.voxels[PERSON] == 0
    assert report2.budget_left == 20


def test_paste_is_seeded():
    labels = _street()
    bank = ObjectBank()
    bank.add(ObjectInstance(PERSON, np.ones((2, 2, 8), bool), "p"))
    a, _ = paste_rare_objects(labels, bank, np.random.default_rng(9), {PERSON: 200}, 10_000)
    b, _ = paste_rare_objects(labels, bank, np.random.default_rng(9), {PERSON: 200}, 10_000)
    assert np.array_equal(a, b)


def test_bad_labels_shape_is_rejected():
    with pytest.raises(ValueError, match=r"\[X, Y, Z\]"):
        extract_instances(np.zeros((4, 4), np.uint8), "x")
