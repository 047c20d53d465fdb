"""`gssc synth`: the SemanticKITTI layout, split-name mapping, seeds independent of N."""

from __future__ import annotations

import json

import numpy as np
import pytest

from clients.cli import main
from models.semkitti import SPLITS, list_frames, raw_to_train, read_bits, read_labels, read_point_labels, read_scan
from models.synthesis import generate_pair
from models.synthesis.writer import frame_for, split_sequences


def test_split_names_map_to_the_official_sequences():
    assert split_sequences("train") == SPLITS["train"] == ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10")
    assert split_sequences("valid") == ("08",)
    assert split_sequences("test")[0] == "11" and split_sequences("test")[-1] == "21"
    assert split_sequences("30,7") == ("30", "07")
    f = frame_for("/r", "train", 13)
    assert (f.sequence, f.frame_id) == ("03", "000013")
    with pytest.raises(ValueError, match="unknown split name"):
        split_sequences("training")


@pytest.mark.slow
def test_synth_writes_frames_the_readers_accept_and_scene_i_does_not_depend_on_n(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["synth", "--scenes", "2", "--seed", "4", "--out", str(a), "--split-name", "valid"]) == 0
    assert (
        main(["synth", "--scenes", "1", "--start", "1", "--seed", "4", "--out", str(b), "--split-name", "valid"]) == 0
    )
    frames = list_frames(a, "valid", require=("occupancy", "label", "invalid", "occluded", "scan", "point_label"))
    assert [f.frame_id for f in frames] == ["000000", "000001"]
    for kind in ("bin", "label", "invalid", "occluded"):
        assert (a / f"sequences/08/voxels/000001.{kind}").read_bytes() == (
            b / f"sequences/08/voxels/000001.{kind}"
        ).read_bytes()
    pair = generate_pair(4, 1)
    raw = read_labels(frames[1].label_path)
    assert raw.dtype == np.uint16 and set(np.unique(raw).tolist()) <= {
        0,
        10,
        11,
        15,
        18,
        20,
        30,
        31,
        32,
        40,
        44,
        48,
        49,
        50,
        51,
        70,
        71,
        72,
        80,
        81,
    }
    assert np.array_equal(raw_to_train(raw), pair.labels)
    assert np.array_equal(read_bits(frames[1].occupancy_path), pair.occupancy)
    assert np.array_equal(read_bits(frames[1].invalid_path), pair.invalid)
    assert np.array_equal(read_bits(frames[1].occluded_path), pair.occluded)
    scan = read_scan(frames[1].scan_path)
    sem, _ = read_point_labels(frames[1].point_label_path, num_points=scan.shape[0])
    assert scan.shape[0] == pair.points.shape[0] and (sem != 0).all()
    manifest = json.loads((a / "synth.json").read_text())
    assert manifest["seed"] == 4 and manifest["sequences"] == ["08"] and manifest["z_convention"] == "v1.1"
    # a second run with another seed into the same root is refused (bad input: exit 2, one line)
    capsys.readouterr()
    assert main(["synth", "--scenes", "1", "--seed", "5", "--out", str(a), "--split-name", "valid"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("gssc synth: ") and "seed" in err


def test_bad_arguments_are_refused(tmp_path, capsys):
    assert main(["synth", "--scenes", "0", "--seed", "1", "--out", str(tmp_path)]) == 2
    assert "at least 1" in capsys.readouterr().err
    assert main(["synth", "--scenes", "1", "--seed", "1", "--out", str(tmp_path), "--split-name", "nope"]) == 2
    assert "unknown split name" in capsys.readouterr().err
