"""The leaderboard zip: written with explicit directory entries, checked against the validator's rules
(docs/method.md, "Grid and files").

``support_refine.validator_problems`` re-implements the validator's rules from docs/method.md, "Grid and
files" directly on ``zipfile``, independently of ``clients.submission``."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest

from clients.submission import SubmissionError, check_submission_zip, frames_by_sequence, write_submission_zip
from models.semkitti import Frame
from support_refine import TEST_SEQUENCES, validator_problems


def _predictions(root: Path, keys: list[str]) -> list[Frame]:
    frames = []
    for key in keys:
        seq, fid = key.split("/")
        frame = Frame(root, seq, fid)
        path = frame.prediction_path(root)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(np.full(2_097_152, 40, dtype=np.uint16).tobytes())
        frames.append(frame)
    return frames


def test_zip_has_directory_entries_and_one_file_per_frame(tmp_path):
    frames = _predictions(tmp_path / "pred", ["11/000000", "11/000005", "13/000000"])
    zip_path = write_submission_zip(
        tmp_path / "pred",
        tmp_path / "sub.zip",
        frames,
        split="test",
        description="name: test\npdf url: -\ncode url: -\n",
    )
    expected = {"11": ["000000", "000005"], "13": ["000000"]}
    assert validator_problems(zip_path, expected) == []
    check_submission_zip(zip_path, frames_by_sequence(frames))
    with zipfile.ZipFile(zip_path) as zf:
        data = zf.read("sequences/11/predictions/000005.label")
    assert np.frombuffer(data, np.uint16).tolist()[:3] == [40, 40, 40]


def test_zip_is_byte_identical_when_written_twice(tmp_path):
    frames = _predictions(tmp_path / "pred", ["11/000000"])
    a = write_submission_zip(tmp_path / "pred", tmp_path / "a.zip", frames).read_bytes()
    b = write_submission_zip(tmp_path / "pred", tmp_path / "b.zip", frames).read_bytes()
    assert a == b


def test_check_rejects_a_missing_frame_and_an_extra_file(tmp_path):
    frames = _predictions(tmp_path / "pred", ["11/000000", "11/000005"])
    zip_path = write_submission_zip(tmp_path / "pred", tmp_path / "sub.zip", frames[:1])
    expected = {"11": ["000000", "000005"]}
    assert validator_problems(zip_path, expected) == ["missing sequences/11/predictions/000005.label"]
    with pytest.raises(SubmissionError, match="missing prediction sequences/11/predictions/000005.label"):
        check_submission_zip(zip_path, expected)
    with zipfile.ZipFile(zip_path, "a") as zf:
        zf.writestr("sequences/11/predictions/notes.txt", b"x")
    with pytest.raises(SubmissionError, match="unexpected entry sequences/11/predictions/notes.txt"):
        check_submission_zip(zip_path, {"11": ["000000"]})


def test_check_rejects_a_zip_without_directory_entries(tmp_path):
    frames = _predictions(tmp_path / "pred", ["11/000000"])
    zip_path = tmp_path / "flat.zip"
    with zipfile.ZipFile(zip_path, "w") as zf:  # what shutil.make_archive-like tools may produce
        zf.write(frames[0].prediction_path(tmp_path / "pred"), "sequences/11/predictions/000000.label")
    assert "no directory entry sequences/" in validator_problems(zip_path, {"11": ["000000"]})
    with pytest.raises(SubmissionError, match="missing directory entry sequences/11/"):
        check_submission_zip(zip_path, {"11": ["000000"]})


def test_check_rejects_a_wrongly_sized_prediction(tmp_path):
    zip_path = tmp_path / "bad.zip"
    with zipfile.ZipFile(zip_path, "w") as zf:
        for d in ["sequences/"] + [
            x for s in TEST_SEQUENCES for x in (f"sequences/{s}/", f"sequences/{s}/predictions/")
        ]:
            zf.writestr(d, b"")
        zf.writestr("sequences/11/predictions/000000.label", np.zeros(2_097_152, np.uint8).tobytes())  # uint8!
    with pytest.raises(SubmissionError, match="2097152 bytes, expected 4194304"):
        check_submission_zip(zip_path, {"11": ["000000"]})


def test_writer_refuses_missing_or_wrong_size_predictions(tmp_path):
    frames = _predictions(tmp_path / "pred", ["11/000000"])
    with pytest.raises(FileNotFoundError, match="1 prediction file"):
        write_submission_zip(tmp_path / "pred", tmp_path / "x.zip", frames + [Frame(tmp_path, "11", "000005")])
    frames[0].prediction_path(tmp_path / "pred").write_bytes(b"\0" * 10)
    with pytest.raises(ValueError, match="4194304 bytes"):
        write_submission_zip(tmp_path / "pred", tmp_path / "x.zip", frames)
    assert not (tmp_path / "x.zip").exists()
