"""The real demo scene of the viewer: frame 08/000000 of the real SemanticKITTI sample (held-out sequence
08, ``models.realdata``), beside the synthetic demo scenes of ``service.demo_scenes``.

Written once, by the demo scenes' background thread, under ``<demo root>/real`` in the SemanticKITTI
layout (``sequences/08/voxels/000000.{bin,label,invalid,occluded}``, ``velodyne/000000.bin``,
``labels/000000.label``), each file renamed into place, then the marker ``REAL_MARKER``:

- ``.bin``: the frame's input sweep in the v1.1 convention the models use
  (:meth:`models.realdata.RealSequence.input_sweep`);
- ``.label``: its accumulated target (:meth:`models.realdata.RealSequence.build_target`: the frame's scan
  and the following labelled ones), uint16 raw ids; a voxel whose majority raw id maps to no class is
  written as raw 1 (outlier), which the official table ignores like the id it replaces;
- ``.invalid``: the voxels outside the target's known region (not scored, drawn "unknown");
- ``velodyne`` / ``labels``: the frame's own scan and point labels, copied, for point-level scores.

The sample root is ``GSSC_VIEWER_REAL_SAMPLE`` if set, else ``models.realdata.SAMPLE_ROOT``. Without the
sample the real scene is absent (logged once), never an error.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from pathlib import Path

import numpy as np

from models.semkitti import Frame

logger = logging.getLogger("gssc.viewer")

REAL_SAMPLE_ENV = "GSSC_VIEWER_REAL_SAMPLE"
REAL_SEQUENCE, REAL_FRAME = "08", "000000"  # held-out sequence 08 (SPEC §11 splits)
REAL_DIR = "real"  # under the demo root; also the key prefix: "real/08/000000"
REAL_KEY = f"{REAL_DIR}/{REAL_SEQUENCE}/{REAL_FRAME}"
REAL_MARKER = "viewer_demo_real.json"
Z_CONVENTION = "v1.1"
# bump when the files written here change meaning (models.realdata's recipe, the encoding above)
REAL_RECIPE = "realdata-accumulated-v1"
TITLE = f"real sweep {REAL_SEQUENCE}/{REAL_FRAME} of SemanticKITTI (held-out sequence {REAL_SEQUENCE})"


def real_sample_root() -> Path:
    """``GSSC_VIEWER_REAL_SAMPLE`` if set, else ``models.realdata.SAMPLE_ROOT``."""
    value = os.environ.get(REAL_SAMPLE_ENV, "").strip()
    if value:
        return Path(value).expanduser()
    from models.realdata import SAMPLE_ROOT

    return SAMPLE_ROOT


def sample_available(sample_root: Path) -> bool:
    """The files the scene needs are there (checked without reading them)."""
    seq = Path(sample_root) / "sequences" / REAL_SEQUENCE
    return all(
        p.is_file()
        for p in (
            Path(sample_root) / "velo_to_cam.tsv",
            seq / "poses.txt",
            seq / "velodyne" / f"{REAL_FRAME}.bin",
            seq / "labels" / f"{REAL_FRAME}.label",
        )
    )


def real_frame(demo_root: Path) -> Frame:
    return Frame(Path(demo_root) / REAL_DIR, REAL_SEQUENCE, REAL_FRAME)


def marker() -> dict:
    return {"sequence": REAL_SEQUENCE, "frame": REAL_FRAME, "z_convention": Z_CONVENTION, "recipe": REAL_RECIPE}


def finished(demo_root: Path) -> bool:
    """The marker matches and every file of the scene is on disk."""
    from models.synthesis.writer import frame_complete

    frame = real_frame(demo_root)
    try:
        found = json.loads((frame.root / REAL_MARKER).read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(found, dict) or any(found.get(k) != v for k, v in marker().items()):
        return False
    return frame_complete(frame)


@dataclasses.dataclass
class RealScene:
    """What the viewer serves of the real frame (grids ``[256, 256, 32]``, v1.1)."""

    sweep: np.ndarray  # bool: the input sweep
    labels: np.ndarray  # uint8 train ids of the accumulated target, 255 = no class
    known: np.ndarray  # bool: the scoring region
    occluded: np.ndarray  # bool: occluded from the frame's own sensor position
    points: np.ndarray  # float32 [N, 4]: the frame's scan
    point_labels: np.ndarray  # uint32 [N]: its .label words (semantic id in the low 16 bits)
    scans: tuple[str, ...]  # the scans accumulated into the target


def load_real_scene(sample_root: Path) -> RealScene:
    """Build the scene from the sample (about 15 s: the target's line-of-sight walks)."""
    from models.realdata import open_sequences

    (seq,) = open_sequences([REAL_SEQUENCE], sample_root)
    if REAL_FRAME not in seq.scan_ids:
        raise FileNotFoundError(f"sequence {REAL_SEQUENCE} of {sample_root} has no labelled scan {REAL_FRAME}")
    target = seq.build_target(REAL_FRAME, version=Z_CONVENTION)
    points, _ = seq.scan(REAL_FRAME)
    words = np.fromfile(seq.dir / "labels" / f"{REAL_FRAME}.label", dtype=np.uint32)
    return RealScene(
        sweep=seq.input_sweep(REAL_FRAME, Z_CONVENTION),
        labels=target.labels,
        known=target.known,
        occluded=target.occluded,
        points=points,
        point_labels=words,
        scans=target.scans,
    )


def raw_target(labels: np.ndarray) -> np.ndarray:
    """Train ids (255 = no class) -> uint16 raw ids; 255 becomes raw 1 (outlier, ignored by the table)."""
    from models.semkitti import IGNORE_INDEX, train_to_raw

    no_class = labels == IGNORE_INDEX
    raw = train_to_raw(np.where(no_class, 0, labels))
    raw[no_class] = 1
    return raw


def write_real_scene(demo_root: Path, scene: RealScene) -> None:
    """Every file of the scene, each renamed into place, then the marker."""
    from models.semkitti import write_bits, write_labels

    frame = real_frame(demo_root)
    for folder in (frame.voxel_dir, frame.scan_path.parent, frame.point_label_path.parent):
        folder.mkdir(parents=True, exist_ok=True)

    def atomic(path: Path, write) -> None:
        tmp = path.with_name(path.name + f".tmp{os.getpid()}")
        write(tmp)
        os.replace(tmp, path)

    marker_path = frame.root / REAL_MARKER
    if marker_path.exists():
        marker_path.unlink()
    atomic(frame.label_path, lambda p: write_labels(p, raw_target(scene.labels)))
    atomic(frame.invalid_path, lambda p: write_bits(p, ~np.asarray(scene.known, bool)))
    atomic(frame.occluded_path, lambda p: write_bits(p, scene.occluded))
    atomic(frame.scan_path, lambda p: np.ascontiguousarray(scene.points, np.float32).tofile(p))
    atomic(frame.point_label_path, lambda p: np.ascontiguousarray(scene.point_labels, np.uint32).tofile(p))
    atomic(frame.occupancy_path, lambda p: write_bits(p, scene.sweep))
    info = {**marker(), "scans": list(scene.scans), "known_fraction": float(np.mean(scene.known))}
    atomic(marker_path, lambda p: p.write_text(json.dumps(info, indent=2, sort_keys=True) + "\n"))


def read_points(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    """The scene's scan and its raw semantic ids -> (float32 ``[N, 4]``, int64 ``[N]``)."""
    from models.semkitti import read_point_labels, read_scan

    points = read_scan(frame.scan_path)
    semantic, _ = read_point_labels(frame.point_label_path, points.shape[0])
    return points, semantic
