"""Leaderboard submission zips: writing one and checking it against the validator's rules
(docs/method.md, "Grid and files").

The SemanticKITTI SSC leaderboard's validator accepts a zip with explicit directory entries
``sequences/``, ``sequences/XX/`` and ``sequences/XX/predictions/`` for every sequence of the split,
exactly one 4,194,304-byte uint16 file ``sequences/XX/predictions/NNNNNN.label`` per frame, and
nothing else except an optional top-level ``description.txt``. A zip written without directory
entries (what ``zip -r`` on some systems or ``shutil.make_archive`` produce) is rejected.
"""

from __future__ import annotations

import logging
import os
import re
import zipfile
from pathlib import Path
from typing import Iterable, Mapping

from models.semkitti import LABEL_BYTES, SPLITS, Frame

log = logging.getLogger(__name__)

# A fixed timestamp makes the zip's bytes a function of its contents only.
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_PREDICTION_RE = re.compile(r"^sequences/(\d{2})/predictions/(\d{6})\.label$")
DESCRIPTION_FILE = "description.txt"


class SubmissionError(ValueError):
    """The zip breaks one or more of the validator's rules; ``problems`` lists every one."""

    def __init__(self, zip_path: Path, problems: list[str]):
        self.zip_path, self.problems = Path(zip_path), list(problems)
        shown = "\n  ".join(self.problems[:30])
        more = f"\n  ... and {len(self.problems) - 30} more" if len(self.problems) > 30 else ""
        super().__init__(f"{zip_path}: {len(self.problems)} problem(s) with the submission zip:\n  {shown}{more}")


def _dir_entry(name: str) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, date_time=_ZIP_DATE)
    info.external_attr = (0o40755 << 16) | 0x10  # unix directory mode + MS-DOS directory flag
    return info


def _file_entry(name: str) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, date_time=_ZIP_DATE)
    info.external_attr = 0o100644 << 16
    info.compress_type = zipfile.ZIP_DEFLATED
    return info


def expected_entries(frames: Iterable[Frame], split_sequences: Iterable[str]) -> tuple[list[str], list[str]]:
    """(directory entries, file entries) a submission of ``frames`` must hold, in writing order."""
    sequences = sorted({f"{int(s):02d}" for s in split_sequences})
    dirs = ["sequences/"]
    for seq in sequences:
        dirs += [f"sequences/{seq}/", f"sequences/{seq}/predictions/"]
    files = sorted(f"sequences/{f.sequence}/predictions/{f.frame_id}.label" for f in frames)
    return dirs, files


def write_submission_zip(
    predictions_root: str | os.PathLike,
    zip_path: str | os.PathLike,
    frames: Iterable[Frame],
    split: str = "test",
    description: str | None = None,
) -> Path:
    """Write ``zip_path`` from ``predictions_root/sequences/XX/predictions/NNNNNN.label`` of ``frames``.

    Directory entries are written for every sequence of ``split`` (all of 11..21 for the test split,
    as the leaderboard requires). The zip is written to a temporary name and renamed into place, so
    an interrupted run never leaves a half-written zip behind. Raises :class:`FileNotFoundError` /
    :class:`ValueError` naming the first missing or wrongly sized prediction before writing anything.
    """
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; known: {sorted(SPLITS)}")
    frames = list(frames)
    predictions_root, zip_path = Path(predictions_root), Path(zip_path)
    dirs, files = expected_entries(frames, SPLITS[split])
    missing = [n for n in files if not (predictions_root / n).is_file()]
    if missing:
        raise FileNotFoundError(
            f"{len(missing)} prediction file(s) missing under {predictions_root}, e.g. {missing[:5]}"
        )
    wrong = [
        (n, (predictions_root / n).stat().st_size)
        for n in files
        if (predictions_root / n).stat().st_size != LABEL_BYTES
    ]
    if wrong:
        raise ValueError(f"prediction files must be {LABEL_BYTES} bytes (uint16 x 2,097,152); wrong sizes: {wrong[:5]}")
    zip_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = zip_path.with_name(f".{zip_path.name}.tmp-{os.getpid()}")
    try:
        with zipfile.ZipFile(tmp, "w") as zf:
            for name in dirs:
                zf.writestr(_dir_entry(name), b"")
            for name in files:
                zf.writestr(_file_entry(name), (predictions_root / name).read_bytes())
            if description is not None:
                zf.writestr(_file_entry(DESCRIPTION_FILE), description.encode("utf-8"))
        os.replace(tmp, zip_path)
    finally:
        tmp.unlink(missing_ok=True)
    log.info("wrote %s: %d directory entries, %d prediction files", zip_path, len(dirs), len(files))
    return zip_path


def check_submission_zip(
    zip_path: str | os.PathLike,
    expected_frames: Mapping[str, Iterable[str]],
    split: str = "test",
) -> None:
    """Check ``zip_path`` against the validator's rules for ``expected_frames`` ({sequence: frame ids}).

    Every problem is collected and raised together in one :class:`SubmissionError`."""
    zip_path = Path(zip_path)
    problems: list[str] = []
    try:
        zf = zipfile.ZipFile(zip_path)
    except (OSError, zipfile.BadZipFile) as exc:
        raise SubmissionError(zip_path, [f"not a readable zip: {exc}"]) from exc
    with zf:
        infos = zf.infolist()
        names = [i.filename for i in infos]
        dupes = sorted({n for n in names if names.count(n) > 1})
        problems += [f"duplicate entry {n}" for n in dupes]
        by_name = {i.filename: i for i in infos}
        split_seqs = sorted(f"{int(s):02d}" for s in SPLITS[split])
        required_dirs = ["sequences/"] + [
            d for s in split_seqs for d in (f"sequences/{s}/", f"sequences/{s}/predictions/")
        ]
        for d in required_dirs:
            if d not in by_name:
                problems.append(f"missing directory entry {d}")
        expected = {
            f"sequences/{int(s):02d}/predictions/{fid}.label" for s, ids in expected_frames.items() for fid in ids
        }
        for name in sorted(expected - set(by_name)):
            problems.append(f"missing prediction {name}")
        for name, info in sorted(by_name.items()):
            if name in required_dirs:
                if not info.is_dir():
                    problems.append(f"{name} is not a directory entry")
                continue
            if name == DESCRIPTION_FILE:
                continue
            if name not in expected:
                why = "unexpected frame" if _PREDICTION_RE.match(name) else "unexpected entry"
                problems.append(f"{why} {name}")
                continue
            if info.file_size != LABEL_BYTES:
                problems.append(f"{name}: {info.file_size} bytes, expected {LABEL_BYTES}")
        if not problems:
            bad = zf.testzip()
            if bad is not None:
                problems.append(f"corrupt member {bad} (CRC mismatch)")
    if problems:
        raise SubmissionError(zip_path, problems)


def frames_by_sequence(frames: Iterable[Frame]) -> dict[str, list[str]]:
    """{sequence: [frame ids]} of ``frames``: the ``expected_frames`` argument of the check."""
    out: dict[str, list[str]] = {}
    for f in frames:
        out.setdefault(f.sequence, []).append(f.frame_id)
    return out
