"""Client-supplied base predictions: with the request, or from a folder of a base's outputs.

Two folder layouts are read, and detected from what the folder holds:

- ``"semantickitti"``: ``<root>/sequences/XX/predictions/NNNNNN.label``, uint16 RAW ids, 4,194,304
  bytes per frame: what every base's own test script (and the leaderboard) writes. LMSCNet's test
  script misspells the folder as ``predicitons/``; that spelling is accepted with a warning.
- ``"refiner"``: ``<root>/XX/NNNNNN_pred.npy``, uint8 TRAIN ids ``[256, 256, 32]``: what the official
  refiner's data pipeline stores.

Every frame read becomes uint8 train ids ``[256, 256, 32]`` (0..19). A raw id that is unknown or
maps to no class (outlier, other-structure, other-object) is an error naming the ids: a base
prediction must name one of the 20 classes in every voxel.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from models.bases.interface import SSCBase
from models.semkitti import (
    GRID_SHAPE,
    IGNORE_INDEX,
    KNOWN_RAW_IDS,
    NUM_CLASSES,
    FormatError,
    MissingFilesError,
    raw_to_train,
    read_labels,
)

log = logging.getLogger(__name__)

LAYOUTS = ("semantickitti", "refiner")
_FRAME_ID = re.compile(r"^\d{6}$")
_SEQUENCE = re.compile(r"^\d{2}$")
_PREDICTION_DIRS = ("predictions", "predicitons")  # the second: LMSCNet's misspelling


def prediction_raw_to_train(raw: np.ndarray, source: str) -> np.ndarray:
    """uint16 raw-id prediction -> uint8 train ids; unknown or class-less raw ids raise, naming them."""
    raw = np.asarray(raw)
    if raw.dtype != np.uint16:
        raise FormatError(f"{source}: raw-id predictions are uint16, got {raw.dtype}")
    present = np.unique(raw)
    unknown = [int(v) for v in present if int(v) not in KNOWN_RAW_IDS]
    if unknown:
        raise FormatError(f"{source}: unknown raw SemanticKITTI ids {unknown[:10]} in a prediction")
    train = raw_to_train(raw, source=source)
    if (train == IGNORE_INDEX).any():
        bad = sorted({int(v) for v in present if raw_to_train(np.array([v], np.uint16))[0] == IGNORE_INDEX})
        raise FormatError(
            f"{source}: raw ids {bad} map to no class (ignored by the evaluator); "
            "a base prediction must name one of the 20 classes in every voxel"
        )
    return train


def check_train_labels(labels: np.ndarray, source: str, shape: tuple[int, ...] = GRID_SHAPE) -> np.ndarray:
    """Validate a train-id grid (integer, values 0..19, ``shape``) -> uint8 array."""
    labels = np.asarray(labels)
    if labels.dtype.kind not in "ui":
        raise FormatError(f"{source}: train-id labels must be integers, got {labels.dtype}")
    if labels.shape != tuple(shape):
        if labels.size == int(np.prod(shape)) and labels.ndim == 1:
            labels = labels.reshape(shape)
        else:
            raise FormatError(f"{source}: expected labels of shape {tuple(shape)}, got {labels.shape}")
    if labels.size and int(labels.max()) >= NUM_CLASSES:
        bad = sorted(int(v) for v in np.unique(labels) if v >= NUM_CLASSES)[:10]
        raise FormatError(f"{source}: train ids must lie in 0..{NUM_CLASSES - 1}, found {bad}")
    return labels.astype(np.uint8, copy=False)


class PredictionFolder:
    """A folder of base predictions in one of :data:`LAYOUTS` (``layout=None`` detects it).

    ``frames()`` -> sorted keys ``"XX/NNNNNN"``; ``read(key)`` -> uint8 train ids ``[256, 256, 32]``.
    """

    def __init__(self, root: str | os.PathLike, layout: str | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"prediction folder {self.root} does not exist")
        if layout is not None and layout not in LAYOUTS:
            raise ValueError(f"unknown prediction layout {layout!r}; known: {', '.join(LAYOUTS)}")
        found = self._scan()
        if layout is None:
            present = [name for name in LAYOUTS if found[name]]
            if not present:
                raise FormatError(
                    f"{self.root}: no base predictions found; expected either "
                    "sequences/XX/predictions/NNNNNN.label (uint16 raw ids) or XX/NNNNNN_pred.npy (uint8 train ids)"
                )
            if len(present) > 1:
                raise FormatError(
                    f"{self.root}: holds predictions in both layouts ({', '.join(present)}); "
                    "choose one (layout=, or --base-layout on the command line)"
                )
            layout = present[0]
        elif not found[layout]:
            raise FormatError(f"{self.root}: no predictions in the {layout!r} layout")
        self.layout = layout
        self._paths: dict[str, Path] = found[layout]
        log.info("prediction folder %s: %d frames, layout %s", self.root, len(self._paths), layout)

    def _scan(self) -> dict[str, dict[str, Path]]:
        kitti: dict[str, Path] = {}
        seq_root = self.root / "sequences"
        if seq_root.is_dir():
            for seq_dir in sorted(p for p in seq_root.iterdir() if p.is_dir() and _SEQUENCE.match(p.name)):
                for dirname in _PREDICTION_DIRS:
                    pred_dir = seq_dir / dirname
                    if not pred_dir.is_dir():
                        continue
                    if dirname != "predictions":
                        log.warning("%s: reading LMSCNet's misspelled %r folder", pred_dir, dirname)
                    for f in sorted(pred_dir.glob("*.label")):
                        if _FRAME_ID.match(f.stem):
                            kitti.setdefault(f"{seq_dir.name}/{f.stem}", f)
        refiner: dict[str, Path] = {}
        for seq_dir in sorted(p for p in self.root.iterdir() if p.is_dir() and _SEQUENCE.match(p.name)):
            for f in sorted(seq_dir.glob("*_pred.npy")):
                frame_id = f.name[: -len("_pred.npy")]
                if _FRAME_ID.match(frame_id):
                    refiner[f"{seq_dir.name}/{frame_id}"] = f
        return {"semantickitti": kitti, "refiner": refiner}

    def frames(self) -> list[str]:
        return sorted(self._paths)

    def __len__(self) -> int:
        return len(self._paths)

    def path(self, key: str) -> Path:
        try:
            return self._paths[key]
        except KeyError:
            raise MissingFilesError([self._expected_path(key)], "base predictions") from None

    def _expected_path(self, key: str) -> Path:
        seq, _, frame_id = key.partition("/")
        if self.layout == "semantickitti":
            return self.root / "sequences" / seq / "predictions" / f"{frame_id}.label"
        return self.root / seq / f"{frame_id}_pred.npy"

    def check_frames(self, keys: Sequence[str]) -> None:
        """Check every prediction of ``keys`` before any work: one :class:`MissingFilesError` listing every
        missing file, or, when some are present but malformed (a ``.label`` of the wrong size, a ``.npy``
        that is not a plain uint8 array of the grid), one :class:`FormatError` listing each with its
        problem (and the missing files too). Only sizes and ``.npy`` headers are read here; the ids are
        checked when a frame is read."""
        missing = [self._expected_path(k) for k in keys if k not in self._paths]
        malformed = [
            f"{self._paths[k]}: {problem}"
            for k in keys
            if k in self._paths
            for problem in [self._file_problem(self._paths[k])]
            if problem
        ]
        if malformed:
            lines = malformed[:50] + ([f"... and {len(malformed) - 50} more"] if len(malformed) > 50 else [])
            lines += [f"{p}: missing" for p in missing[:50]]
            raise FormatError(
                f"{self.root}: {len(malformed)} malformed and {len(missing)} missing base predictions "
                f"({self.layout} layout):\n  " + "\n  ".join(lines)
            )
        if missing:
            raise MissingFilesError(missing, "base predictions")

    def _file_problem(self, path: Path) -> str | None:
        """Why the file at ``path`` cannot be a prediction of this layout (None: it can), from its size or header."""
        expected = int(np.prod(GRID_SHAPE))
        if self.layout == "semantickitti":
            size = path.stat().st_size
            if size != 2 * expected:
                return f"{size} bytes, a .label of the grid {GRID_SHAPE} holds {2 * expected} (uint16 raw ids)"
            return None
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            return f"not a plain .npy array ({exc})"
        if arr.dtype != np.uint8:
            return f"dtype {arr.dtype}, the refiner layout stores uint8 train ids"
        if arr.shape != GRID_SHAPE and not (arr.ndim == 1 and arr.size == expected):
            return f"shape {arr.shape}, expected {GRID_SHAPE}"
        return None

    def read(self, key: str) -> np.ndarray:
        """Frame ``"XX/NNNNNN"`` -> uint8 train ids ``[256, 256, 32]``."""
        path = self.path(key)
        if self.layout == "semantickitti":
            return prediction_raw_to_train(read_labels(path), str(path))
        try:
            arr = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise FormatError(f"{path}: not a plain .npy array ({exc})") from exc
        if arr.dtype != np.uint8:
            raise FormatError(f"{path}: the refiner layout stores uint8 train ids, got {arr.dtype}")
        return check_train_labels(arr, str(path))


def labels_to_scores(labels: torch.Tensor, num_classes: int = NUM_CLASSES) -> torch.Tensor:
    """uint8/int64 train ids ``[B, X, Y, Z]`` -> one-hot float32 scores ``[B, C, X, Y, Z]``."""
    return F.one_hot(labels.long(), num_classes).permute(0, 4, 1, 2, 3).float()


class PrecomputedBase(SSCBase):
    """A base whose predictions were computed elsewhere: passed in as labels, or read from a folder.

    ``forward(occupancy [B,1,X,Y,Z], scans=None, *, labels=None, frames=None) -> [B,20,X,Y,Z]``
    float32 one-hot scores (their argmax is the given prediction). Give either ``labels`` (train ids
    ``[B, X, Y, Z]`` or ``[X, Y, Z]``, integer tensor or array) or ``frames`` (keys ``"XX/NNNNNN"`` of
    ``folder``). ``occupancy`` may be ``None``; when given, its grid must match the labels'.
    """

    needs_scan = False

    def __init__(self, folder: PredictionFolder | str | os.PathLike | None = None, layout: str | None = None):
        super().__init__()
        if folder is not None and not isinstance(folder, PredictionFolder):
            folder = PredictionFolder(folder, layout)
        self.folder = folder
        self.config = {"folder": str(folder.root) if folder else None, "layout": folder.layout if folder else None}

    def load_labels(self, labels=None, frames: Sequence[str] | None = None) -> torch.Tensor:
        """The prediction as uint8 train ids ``[B, X, Y, Z]`` (from ``labels`` or the folder's ``frames``)."""
        if (labels is None) == (frames is None):
            raise ValueError("PrecomputedBase needs exactly one of labels= (train ids) or frames= (folder keys)")
        if frames is not None:
            if self.folder is None:
                raise ValueError("PrecomputedBase: frames= given but no prediction folder was configured")
            self.folder.check_frames(frames)
            return torch.from_numpy(np.stack([self.folder.read(k) for k in frames]))
        arr = labels.cpu().numpy() if isinstance(labels, torch.Tensor) else np.asarray(labels)
        if arr.ndim == 3:
            arr = arr[None]
        if arr.ndim != 4:
            raise FormatError(f"base labels must be [B, X, Y, Z] or [X, Y, Z] train ids, got shape {arr.shape}")
        return torch.from_numpy(check_train_labels(arr, "base labels", arr.shape))

    def forward(
        self, occupancy: torch.Tensor | None = None, scans=None, *, labels=None, frames: Sequence[str] | None = None
    ) -> torch.Tensor:
        train = self.load_labels(labels, frames)
        if occupancy is not None and tuple(occupancy.shape[-3:]) != tuple(train.shape[-3:]):
            raise ValueError(
                f"base labels {tuple(train.shape[-3:])} and occupancy {tuple(occupancy.shape[-3:])} "
                "cover different grids"
            )
        if occupancy is not None and occupancy.shape[0] != train.shape[0]:
            raise ValueError(f"{train.shape[0]} base predictions for a batch of {occupancy.shape[0]}")
        scores = labels_to_scores(train, self.num_classes)
        return scores.to(occupancy.device) if occupancy is not None else scores

    @torch.no_grad()
    def predict_labels(
        self, occupancy: torch.Tensor | None = None, scans=None, *, labels=None, frames: Sequence[str] | None = None
    ) -> torch.Tensor:
        """The prediction itself, uint8 ``[B, X, Y, Z]`` (no one-hot round trip)."""
        return self.load_labels(labels, frames)


def build_precomputed(config: dict) -> PrecomputedBase:
    """Architecture builder: ``{"folder": path or None, "layout": name or None}``."""
    unknown = set(config) - {"folder", "layout"}
    if unknown:
        raise ValueError(f"precomputed base: unknown config keys {sorted(unknown)}")
    return PrecomputedBase(config.get("folder"), config.get("layout"))
