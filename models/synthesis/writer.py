"""Write synthetic pairs as a SemanticKITTI root that `gssc eval` and the trainers read directly.

Layout: ``<root>/sequences/XX/voxels/NNNNNN.{bin,label,invalid,occluded}`` (labels as uint16 raw ids),
``<root>/sequences/XX/velodyne/NNNNNN.bin`` and ``labels/NNNNNN.label`` (the sweep's points and the
raw label of the voxel each one marked), and ``<root>/synth.json`` (what generated the root).

Split names map to sequence ids with the official splits (``models.semkitti.SPLITS``): ``train`` ->
00..07, 09, 10; ``valid`` -> 08; ``test`` -> 11..21; or an explicit comma-separated list of sequence
ids (``"30"`` or ``"30,31"``). Scene i goes to sequence ``seqs[i % len(seqs)]`` with frame id ``i``
(six digits), so a file name gives back its scene index.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from models.semkitti import SPLITS, Frame, train_to_raw, write_bits, write_labels
from models.synthesis.pairs import ScenePair

FILE_KINDS = ("occupancy_path", "label_path", "invalid_path", "occluded_path", "scan_path", "point_label_path")


def split_sequences(split_name: str) -> tuple[str, ...]:
    """``train`` / ``valid`` / ``test`` or ``"NN[,NN...]"`` -> the sequence ids scenes cycle through."""
    if split_name in SPLITS:
        return SPLITS[split_name]
    parts = [p.strip() for p in split_name.split(",") if p.strip()]
    if not parts or not all(p.isdigit() and 0 <= int(p) <= 99 for p in parts):
        raise ValueError(
            f"unknown split name {split_name!r}: use one of {sorted(SPLITS)} or comma-separated sequence ids 00..99"
        )
    return tuple(f"{int(p):02d}" for p in parts)


def frame_for(root: str | os.PathLike, split_name: str, index: int) -> Frame:
    seqs = split_sequences(split_name)
    return Frame(Path(root), seqs[index % len(seqs)], f"{index:06d}")


def frame_complete(frame: Frame) -> bool:
    return all(getattr(frame, k).exists() for k in FILE_KINDS)


def write_pair(frame: Frame, pair: ScenePair) -> None:
    """Write every file of one frame; each is written to a temporary name and renamed into place, so a
    killed run never leaves a truncated file under its final name."""
    raw = train_to_raw(pair.labels)
    frame.voxel_dir.mkdir(parents=True, exist_ok=True)
    frame.scan_path.parent.mkdir(parents=True, exist_ok=True)
    frame.point_label_path.parent.mkdir(parents=True, exist_ok=True)

    def atomic(path: Path, write) -> None:
        tmp = path.with_name(path.name + ".tmp")
        write(tmp)
        os.replace(tmp, path)

    # the occupancy file goes last: frames are discovered from voxels/*.bin
    atomic(frame.label_path, lambda p: write_labels(p, raw))
    atomic(frame.invalid_path, lambda p: write_bits(p, pair.invalid))
    atomic(frame.occluded_path, lambda p: write_bits(p, pair.occluded))
    pts = np.ascontiguousarray(pair.points, dtype=np.float32)
    atomic(frame.scan_path, lambda p: pts.tofile(p))
    point_raw = train_to_raw(pair.point_labels).astype(np.uint32)  # semantic in the low 16 bits, instance 0
    atomic(frame.point_label_path, lambda p: point_raw.tofile(p))
    atomic(frame.occupancy_path, lambda p: write_bits(p, pair.occupancy))


def write_manifest(root: str | os.PathLike, info: dict) -> None:
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    path = root / "synth.json"
    if path.exists():
        old = json.loads(path.read_text())
        for key in ("seed", "split_name", "generator"):
            if key in old and old[key] != info.get(key):
                raise ValueError(
                    f"{path}: this root was generated with {key}={old[key]!r}, not {info.get(key)!r}; "
                    "use another --out or --overwrite"
                )
        info = {**old, **info, "scenes": max(int(old.get("scenes", 0)), int(info.get("scenes", 0)))}
    path.write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")


def pool_digest(root: str | os.PathLike, split_name: str, scenes: int) -> str:
    """sha256 over every file of scenes 0..scenes-1 of a root, in index order and ``FILE_KINDS`` order
    (each file's path relative to the root, a NUL, its bytes). Raises if a frame is incomplete."""
    import hashlib

    root = Path(root)
    digest = hashlib.sha256()
    for i in range(int(scenes)):
        frame = frame_for(root, split_name, i)
        for kind in FILE_KINDS:
            path = getattr(frame, kind)
            if not path.exists():
                raise FileNotFoundError(f"{path}: missing (scene {i} of {root} is incomplete)")
            digest.update(str(path.relative_to(root)).encode() + b"\0")
            digest.update(path.read_bytes())
    return digest.hexdigest()
