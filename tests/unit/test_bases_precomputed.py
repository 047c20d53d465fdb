"""Client-supplied base predictions: both folder layouts, detection, and the errors for bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.bases import PrecomputedBase, PredictionFolder, get_base
from models.geometry import voxelize
from models.semkitti import (
    GRID_SHAPE,
    FormatError,
    MissingFilesError,
    raw_to_train,
    read_bits,
    read_point_labels,
    read_scan,
    train_to_raw,
    write_labels,
)


def _labels(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 20, size=GRID_SHAPE, dtype=np.uint8)


def _write_kitti(root, key, train, folder="predictions"):
    seq, frame_id = key.split("/")
    d = root / "sequences" / seq / folder
    d.mkdir(parents=True, exist_ok=True)
    write_labels(d / f"{frame_id}.label", train_to_raw(train))


def _write_refiner(root, key, train):
    seq, frame_id = key.split("/")
    (root / seq).mkdir(parents=True, exist_ok=True)
    np.save(root / seq / f"{frame_id}_pred.npy", train)


def test_semantickitti_layout_is_detected_and_read_as_train_ids(tmp_path):
    a, b = _labels(0), _labels(1)
    _write_kitti(tmp_path, "08/000000", a)
    _write_kitti(tmp_path, "08/000005", b)
    folder = PredictionFolder(tmp_path)
    assert folder.layout == "semantickitti"
    assert folder.frames() == ["08/000000", "08/000005"]
    got = folder.read("08/000005")
    assert got.dtype == np.uint8 and np.array_equal(got, b)


def test_refiner_layout_is_detected_and_read(tmp_path):
    a = _labels(2)
    _write_refiner(tmp_path, "08/000010", a)
    folder = PredictionFolder(tmp_path)
    assert folder.layout == "refiner"
    assert np.array_equal(folder.read("08/000010"), a)


def test_lmscnet_misspelled_folder_is_accepted(tmp_path):
    a = _labels(3)
    _write_kitti(tmp_path, "08/000000", a, folder="predicitons")
    assert np.array_equal(PredictionFolder(tmp_path).read("08/000000"), a)


def test_folder_errors_name_the_problem(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        PredictionFolder(tmp_path / "nope")
    with pytest.raises(FormatError, match="no base predictions found"):
        PredictionFolder(tmp_path)
    _write_kitti(tmp_path, "08/000000", _labels(0))
    _write_refiner(tmp_path, "08/000000", _labels(0))
    with pytest.raises(FormatError, match="both layouts"):
        PredictionFolder(tmp_path)
    assert PredictionFolder(tmp_path, layout="refiner").layout == "refiner"
    with pytest.raises(MissingFilesError, match="000099"):
        PredictionFolder(tmp_path, layout="refiner").check_frames(["08/000000", "08/000099"])


def test_bad_prediction_contents_are_rejected(tmp_path):
    raw = train_to_raw(_labels(0))
    raw[0, 0, 0] = 52  # other-structure: maps to no class
    d = tmp_path / "k" / "sequences" / "08" / "predictions"
    d.mkdir(parents=True)
    write_labels(d / "000000.label", raw)
    raw[0, 0, 0] = 7  # not a SemanticKITTI id
    write_labels(d / "000005.label", raw)
    (d / "000010.label").write_bytes(b"\0" * 1000)  # truncated
    folder = PredictionFolder(tmp_path / "k")
    with pytest.raises(FormatError, match=r"raw ids \[52\] map to no class"):
        folder.read("08/000000")
    with pytest.raises(FormatError, match=r"unknown raw SemanticKITTI ids \[7\]"):
        folder.read("08/000005")
    with pytest.raises(FormatError, match="truncated"):
        folder.read("08/000010")
    r = tmp_path / "r" / "08"
    r.mkdir(parents=True)
    np.save(r / "000000_pred.npy", _labels(0).astype(np.int64))
    np.save(r / "000005_pred.npy", np.full(GRID_SHAPE, 255, np.uint8))
    np.save(r / "000010_pred.npy", np.zeros((256, 256, 16), np.uint8))
    folder = PredictionFolder(tmp_path / "r")
    with pytest.raises(FormatError, match="uint8 train ids, got int64"):
        folder.read("08/000000")
    with pytest.raises(FormatError, match=r"0..19, found \[255\]"):
        folder.read("08/000005")
    with pytest.raises(FormatError, match="shape"):
        folder.read("08/000010")


def test_a_partial_folder_lists_every_malformed_and_missing_file_before_any_read(tmp_path):
    """Sizes and .npy headers are checked for every frame up front, each problem named with its file."""
    d = tmp_path / "k" / "sequences" / "08" / "predictions"
    _write_kitti(tmp_path / "k", "08/000000", _labels(0))
    (d / "000005.label").write_bytes(b"\0" * 1000)  # truncated
    (d / "000010.label").write_bytes(b"\0" * (2 * 256 * 256 * 32 + 2))  # two bytes too many
    folder = PredictionFolder(tmp_path / "k")
    with pytest.raises(FormatError) as err:
        folder.check_frames(["08/000000", "08/000005", "08/000010", "08/000015"])
    text = str(err.value)
    assert "2 malformed and 1 missing" in text
    assert "000005.label: 1000 bytes" in text and f"000010.label: {2 * 256 * 256 * 32 + 2} bytes" in text
    assert "000015.label: missing" in text and "000000.label" not in text
    folder.check_frames(["08/000000"])  # a well-formed frame passes
    r = tmp_path / "r" / "08"
    r.mkdir(parents=True)
    np.save(r / "000000_pred.npy", _labels(0))
    np.save(r / "000005_pred.npy", _labels(0).astype(np.int64))
    np.save(r / "000010_pred.npy", np.zeros((256, 256, 16), np.uint8))
    (r / "000015_pred.npy").write_bytes(b"not numpy")
    folder = PredictionFolder(tmp_path / "r")
    with pytest.raises(FormatError) as err:
        folder.check_frames(["08/000000", "08/000005", "08/000010", "08/000015"])
    text = str(err.value)
    assert "3 malformed and 0 missing" in text and "000000_pred.npy" not in text
    assert "000005_pred.npy: dtype int64" in text and "000010_pred.npy: shape (256, 256, 16)" in text
    assert "000015_pred.npy: not a plain .npy array" in text


def test_base_returns_one_hot_scores_of_the_given_labels(tmp_path):
    a = _labels(4)
    _write_refiner(tmp_path, "00/000000", a)
    base = get_base("precomputed", {"folder": str(tmp_path)})
    scores = base(None, frames=["00/000000"])
    assert scores.shape == (1, 20, 256, 256, 32) and scores.dtype == torch.float32
    assert torch.equal(scores.sum(1), torch.ones(1, 256, 256, 32))
    assert np.array_equal(scores.argmax(1)[0].numpy(), a)
    direct = PrecomputedBase()
    assert np.array_equal(direct.predict_labels(labels=a)[0].numpy(), a)
    with pytest.raises(ValueError, match="exactly one of"):
        direct()
    with pytest.raises(ValueError, match="different grids"):
        direct(torch.zeros(1, 1, 64, 64, 16), labels=a)
    with pytest.raises(FormatError, match="0..19"):
        direct(labels=a.astype(np.int64) + 1)


def test_runs_on_a_real_sweep(mini_root):
    """A prediction made of the real scan's own point labels (voxelised per class) on the real sweep."""
    seq = mini_root / "sequences" / "08"
    points = read_scan(seq / "velodyne" / "000000.bin")
    sem, _ = read_point_labels(seq / "labels" / "000000.label")
    train = raw_to_train(sem)
    labels = np.zeros(GRID_SHAPE, np.uint8)
    for c in range(1, 20):
        labels[voxelize(points, train, version="v1.0", keep_label=lambda t, c=c: t == c)] = c
    occupancy = torch.from_numpy(read_bits(seq / "voxels" / "000000.bin")).float()[None, None]
    scores = PrecomputedBase()(occupancy, labels=labels)
    assert scores.shape == (1, 20, 256, 256, 32)
    pred = scores.argmax(1)[0].numpy()
    assert np.array_equal(pred, labels)
    # data/real/README: voxelising the labelled scan adds only 1-5 voxels beyond the official sweep
    assert ((pred > 0) & (occupancy[0, 0].numpy() == 0)).sum() <= 5
    assert (pred > 0).sum() > 10_000
