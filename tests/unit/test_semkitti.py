"""SemanticKITTI formats against the real files (expected values from MANIFEST.tsv) and docs/method.md,
"Grid and files", "Label map"."""

from __future__ import annotations

import ast
import hashlib
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from models import semkitti as sk


def _manifest(real_data: Path) -> dict[str, dict]:
    """MANIFEST.tsv -> {path: {"bytes": int, "sha256": str, "points"/"set_bits"/"sem_ids": ...}}."""
    rows = {}
    lines = (real_data / "MANIFEST.tsv").read_text().splitlines()
    assert lines[0].split("\t") == ["path", "bytes", "sha256", "content"]
    for line in lines[1:]:
        path, size, sha, content = (line.split("\t") + [""])[:4]
        row = {"bytes": int(size), "sha256": sha}
        if content:
            # e.g. "points=50 sem_ids={0: 2, 50: 25}" or "set_bits=12866"
            key_values = content.split(" ", 1) if content.startswith("points=") else [content]
            for kv in key_values:
                key, value = kv.split("=", 1)
                row[key] = ast.literal_eval(value)
        rows[path] = row
    return rows


@pytest.fixture(scope="module")
def manifest(real_data):
    return _manifest(real_data)


def _entries(manifest, suffixes, under="semantickitti_mini_v1.0/"):
    return sorted(p for p in manifest if p.startswith(under) and p.endswith(suffixes))


# --- the real files -----------------------------------------------------------------------------


def test_manifest_lists_the_real_files(manifest):
    assert (
        len(_entries(manifest, (".bin", ".invalid", ".occluded"), "semantickitti_mini_v1.0/sequences/08/voxels")) == 30
    )
    assert len(_entries(manifest, (".label",), "semantickitti_mini_v1.0/sequences/")) == 4


def test_packed_bit_files_decode_to_listed_set_bits(real_data, manifest):
    paths = [p for p in _entries(manifest, (".bin", ".invalid", ".occluded")) if "/voxels/" in p]
    assert len(paths) == 36
    for rel in paths:
        path = real_data / rel
        assert path.stat().st_size == manifest[rel]["bytes"] == sk.PACKED_BYTES
        grid = sk.read_bits(path)
        assert grid.shape == (256, 256, 32) and grid.dtype == bool
        assert int(grid.sum()) == manifest[rel]["set_bits"], rel


def test_v10_files_have_an_empty_bottom_layer(mini_root):
    # README of data/real: z-layer 0 of every v1.0 .bin is empty (the +1 shift)
    for frame in sk.list_frames(mini_root, sequences=["00", "08"]):
        assert not sk.read_bits(frame.occupancy_path)[:, :, 0].any()


def test_bin_and_invalid_are_disjoint_and_occluded_covers_both(mini_root):
    frames = sk.list_frames(mini_root, sequences=["00", "08"], require=("occupancy", "invalid", "occluded"))
    assert len(frames) == 12
    for frame in frames:
        occ, inv, ocl = (sk.read_bits(p) for p in (frame.occupancy_path, frame.invalid_path, frame.occluded_path))
        assert not (occ & inv).any(), frame.key
        assert not ((occ | inv) & ~ocl).any(), frame.key


def test_scans_and_point_labels_match_manifest(real_data, manifest):
    label_paths = _entries(manifest, (".label",), "semantickitti_mini_v1.0/sequences/")
    label_paths += _entries(manifest, (".label",), "mmdet3d_tiny/semantickitti/")
    assert len(label_paths) == 5
    for rel in label_paths:
        scan_rel = rel.replace("/labels/", "/velodyne/").replace(".label", ".bin")
        scan = sk.read_scan(real_data / scan_rel)
        assert scan.dtype == np.float32 and scan.shape == (manifest[scan_rel]["points"], 4)
        sem, inst = sk.read_point_labels(real_data / rel, num_points=scan.shape[0])
        assert sem.dtype == np.uint16 and inst.dtype == np.uint16 and sem.shape == (scan.shape[0],)
        assert dict(Counter(sem.tolist())) == manifest[rel]["sem_ids"], rel


def test_mmdet3d_fixture_semantic_ids(real_data, manifest):
    rel = "mmdet3d_tiny/semantickitti/sequences/00/labels/000000.label"
    raw = (real_data / rel).read_bytes()
    assert hashlib.sha256(raw).hexdigest() == manifest[rel]["sha256"]
    sem, _ = sk.read_point_labels(real_data / rel)
    assert sem.shape == (50,)
    assert dict(Counter(sem.tolist())) == {0: 2, 50: 25, 52: 1, 70: 17, 71: 3, 80: 2}
    # the evaluator's map: 52 (other-structure) is ignored, 50 building, 70 vegetation, 71 trunk, 80 pole
    assert sorted(set(sk.raw_to_train(sem).tolist())) == [0, 13, 15, 16, 18, 255]


# --- bit order, sizes, errors -------------------------------------------------------------------


def test_bit_order_is_msb_first_and_z_fastest():
    grid = np.zeros(sk.GRID_SHAPE, dtype=bool)
    grid[0, 0, 0] = True  # flat 0 -> byte 0, bit 7
    grid[0, 0, 15] = True  # flat 15 -> byte 1, bit 0
    grid[1, 0, 0] = True  # flat 256*32 = 8192 -> byte 1024, bit 7
    grid[0, 1, 1] = True  # flat 33 -> byte 4, bit 6
    packed = np.frombuffer(sk.pack_bits(grid), dtype=np.uint8)
    assert packed.size == 262_144
    expected = np.zeros(262_144, dtype=np.uint8)
    expected[0], expected[1], expected[1024], expected[4] = 0x80, 0x01, 0x80, 0x40
    np.testing.assert_array_equal(packed, expected)
    np.testing.assert_array_equal(sk.unpack_bits(packed.tobytes()), grid)


def test_bits_and_labels_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    grid = rng.random(sk.GRID_SHAPE) < 0.1
    sk.write_bits(tmp_path / "a.bin", grid)
    np.testing.assert_array_equal(sk.read_bits(tmp_path / "a.bin"), grid)
    labels = sk.TRAIN_TO_RAW[rng.integers(0, 20, sk.GRID_SHAPE)]
    sk.write_labels(tmp_path / "a.label", labels)
    assert (tmp_path / "a.label").stat().st_size == 4_194_304
    np.testing.assert_array_equal(sk.read_labels(tmp_path / "a.label"), labels)


@pytest.mark.parametrize("size", [0, 262_143, 262_145])
def test_wrong_size_bit_file_names_file_and_expectation(tmp_path, size):
    path = tmp_path / "000000.invalid"
    path.write_bytes(b"\0" * size)
    with pytest.raises(sk.FormatError, match=r"000000\.invalid.*expected 262144 bytes, found " + str(size)):
        sk.read_bits(path)


def test_truncated_label_file(tmp_path):
    path = tmp_path / "000000.label"
    path.write_bytes(b"\0" * 1000)
    with pytest.raises(sk.FormatError, match=r"000000\.label: truncated .*expected 4194304 bytes, found 1000"):
        sk.read_labels(path)
    with pytest.raises(FileNotFoundError, match="missing"):
        sk.read_labels(tmp_path / "nope.label")


def test_unknown_raw_ids_strict(tmp_path):
    labels = np.zeros(sk.GRID_SHAPE, dtype=np.uint16)
    labels[0, 0, :3] = (7, 300, 40)
    sk.write_labels(tmp_path / "x.label", labels)
    sk.read_labels(tmp_path / "x.label")  # the evaluator reads them (as ignored)
    with pytest.raises(sk.FormatError, match=r"x\.label: unknown raw SemanticKITTI ids \[7, 300\]"):
        sk.read_labels(tmp_path / "x.label", strict=True)
    with pytest.raises(sk.FormatError, match=r"unknown raw SemanticKITTI ids \[7\]"):
        sk.raw_to_train(np.array([7, 10], dtype=np.uint16), strict=True)


def test_write_labels_rejects_train_ids(tmp_path):
    with pytest.raises(sk.FormatError, match="uint16 raw ids"):
        sk.write_labels(tmp_path / "x.label", np.zeros(sk.GRID_SHAPE, dtype=np.uint8))


def test_scan_and_point_label_errors(tmp_path):
    (tmp_path / "s.bin").write_bytes(b"\0" * 20)
    with pytest.raises(sk.FormatError, match=r"s\.bin.*multiple of 16"):
        sk.read_scan(tmp_path / "s.bin")
    (tmp_path / "l.label").write_bytes(b"\0" * 8)
    with pytest.raises(sk.FormatError, match=r"l\.label: expected 3 point labels"):
        sk.read_point_labels(tmp_path / "l.label", num_points=3)


def test_point_label_halves():
    # semantic = low 16 bits, instance = high 16 bits
    import tempfile

    with tempfile.NamedTemporaryFile(suffix=".label") as fh:
        np.array([(7 << 16) | 252, 40], dtype=np.uint32).tofile(fh.name)
        sem, inst = sk.read_point_labels(fh.name)
    assert sem.tolist() == [252, 40] and inst.tolist() == [7, 0]


# --- label maps (expected values typed in from docs/method.md, "Label map") --------------------------

SPEC_RAW_TO_TRAIN = {
    0: 0,
    10: 1,
    11: 2,
    13: 5,
    15: 3,
    16: 5,
    18: 4,
    20: 5,
    30: 6,
    31: 7,
    32: 8,
    40: 9,
    44: 10,
    48: 11,
    49: 12,
    50: 13,
    51: 14,
    60: 9,
    70: 15,
    71: 16,
    72: 17,
    80: 18,
    81: 19,
    252: 1,
    253: 7,
    254: 6,
    255: 8,
    256: 5,
    257: 5,
    258: 4,
    259: 5,
}
SPEC_TRAIN_TO_RAW = [0, 10, 11, 15, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 70, 71, 72, 80, 81]


def test_raw_to_train_matches_spec_table():
    for raw, train in SPEC_RAW_TO_TRAIN.items():
        assert sk.raw_to_train(np.array([raw], dtype=np.uint16))[0] == train, raw
    for ignored in (1, 52, 99, 2, 7, 100, 251, 260, 358, 359, 1000, 65535):
        assert sk.raw_to_train(np.array([ignored], dtype=np.uint16))[0] == 255, ignored
    assert sk.raw_to_train(np.array([255], dtype=np.uint16))[0] == 8  # moving-motorcyclist, not ignore


def test_train_to_raw_inverse():
    np.testing.assert_array_equal(sk.train_to_raw(np.arange(20)), SPEC_TRAIN_TO_RAW)
    np.testing.assert_array_equal(sk.raw_to_train(sk.train_to_raw(np.arange(20))), np.arange(20))
    assert sk.train_to_raw(np.arange(20)).dtype == np.uint16
    with pytest.raises(sk.FormatError, match="0..19"):
        sk.train_to_raw(np.array([20]))
    with pytest.raises(sk.FormatError, match="0..19"):
        sk.train_to_raw(np.array([255]))


def test_names_colours_splits():
    assert sk.CLASS_NAMES[1] == "car" and sk.CLASS_NAMES[8] == "motorcyclist" and sk.CLASS_NAMES[19] == "traffic-sign"
    assert len(sk.CLASS_NAMES) == 20 and sk.VRU_CLASSES == (6, 7, 8)
    assert tuple(sk.COLORS_BGR[1]) == (245, 150, 100) and tuple(sk.COLORS_RGB[1]) == (100, 150, 245)
    assert tuple(sk.COLORS_BGR[6]) == (30, 30, 255) and tuple(sk.COLORS_BGR[0]) == (0, 0, 0)
    assert sk.SPLITS["train"] == ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10")
    assert sk.SPLITS["valid"] == ("08",)
    assert sk.SPLITS["test"] == tuple(str(i) for i in range(11, 22))


# --- the dataset walker -------------------------------------------------------------------------


def test_walker_on_the_real_mini_root(mini_root):
    frames = sk.list_frames(mini_root, "valid", require=("occupancy", "invalid", "occluded"))
    assert [f.key for f in frames] == [f"08/{i:06d}" for i in range(0, 50, 5)]
    assert [f.key for f in sk.iter_frames(mini_root, sequences=["0"])] == ["00/000000", "00/000005"]
    assert frames[0].scan_path.is_file() and frames[0].point_label_path.is_file()
    assert frames[0].prediction_path("/p") == Path("/p/sequences/08/predictions/000000.label")


def test_walker_lists_every_missing_file(mini_root):
    with pytest.raises(sk.MissingFilesError) as err:
        sk.list_frames(mini_root, "valid", require=("label", "scan"))
    # 10 voxel labels are missing, and 8 of the 10 frames have no velodyne scan
    assert len(err.value.missing) == 18
    assert "18 missing files" in str(err.value) and "08/voxels/000045.label" in str(err.value)
    with pytest.raises(sk.MissingFilesError) as err:
        sk.list_frames(mini_root, "train")
    assert len(err.value.missing) == 9 and "sequences/01/voxels" in str(err.value)


def test_walker_bad_arguments(mini_root):
    with pytest.raises(ValueError, match="unknown split"):
        sk.list_frames(mini_root, "val")
    with pytest.raises(ValueError, match="unknown frame file kind"):
        sk.list_frames(mini_root, require=("labels",))
