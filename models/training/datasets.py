"""Datasets over SemanticKITTI roots (real or PS³ synthetic) and mixed pools of them.

A sample is a dict of numpy grids in our ``[X, Y, Z]`` order:

- ``occupancy``   bool  ``[X, Y, Z]``  the input sweep (``voxels/*.bin``),
- ``labels``      uint8 ``[X, Y, Z]``  train ids 0..19, 255 = ignore (unknown raw ids and, by
  default, the ``.invalid`` voxels, which the official evaluator never scores),
- ``base_labels`` uint8 ``[X, Y, Z]``  a frozen base's prediction (train ids), when the source names a
  base-predictions root (written by ``gssc dump-base``),
- ``key``         str   ``"SS/NNNNNN"`` (not augmented).

Which sample sits at which position of the run is a pure function of (seed, position): a resumed
or multi-process run reads the same samples with the same augmentation (see :class:`SampleOrder`).
"""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from models.semkitti import (
    IGNORE_INDEX,
    NUM_CLASSES,
    FormatError,
    Frame,
    list_frames,
    raw_to_train,
    read_bits,
    read_labels,
)
from models.training.augment import apply_to_sample, random_crop_xy, random_d4_element

log = logging.getLogger(__name__)


def base_prediction_paths(predictions_root: str | os.PathLike, frame: Frame) -> tuple[Path, Path]:
    """The two layouts a precomputed base prediction is read from:
    ``sequences/SS/predictions/NNNNNN.label`` (uint16 raw ids) and ``SS/NNNNNN_pred.npy``
    (uint8 train ids ``[256, 256, 32]``)."""
    root = Path(predictions_root)
    return frame.prediction_path(root), root / frame.sequence / f"{frame.frame_id}_pred.npy"


def read_base_prediction(predictions_root: str | os.PathLike, frame: Frame) -> np.ndarray:
    """A base prediction as uint8 train ids ``[256, 256, 32]`` (the ``.npy`` layout first)."""
    label_path, npy_path = base_prediction_paths(predictions_root, frame)
    if npy_path.exists():
        pred = np.load(npy_path, allow_pickle=False)
        if pred.dtype != np.uint8 or pred.ndim != 3:
            raise FormatError(f"{npy_path}: expected uint8 train ids [X, Y, Z], got {pred.dtype} {pred.shape}")
        if pred.max(initial=0) >= NUM_CLASSES:
            raise FormatError(f"{npy_path}: train ids must lie in 0..{NUM_CLASSES - 1}, found {int(pred.max())}")
        return pred
    if label_path.exists():
        pred = raw_to_train(read_labels(label_path), strict=True, source=str(label_path))
        if pred.max(initial=0) >= NUM_CLASSES:
            raise FormatError(f"{label_path}: a base prediction holds an ignored raw id")
        return pred
    raise FileNotFoundError(
        f"no base prediction for {frame.key} under {predictions_root} "
        f"(looked for {npy_path} and {label_path}); run `gssc dump-base` first"
    )


@dataclasses.dataclass
class SourceSpec:
    """One dataset root of a pool. ``sequences`` overrides ``split``; ``first`` / ``limit`` take a
    slice of the sorted frames; ``base_predictions`` names a ``gssc dump-base`` output root."""

    root: str
    split: str = "train"
    sequences: list[str] | None = None
    weight: float = 1.0
    base_predictions: str | None = None
    ignore_invalid: bool = True
    first: int = 0
    limit: int | None = None

    @classmethod
    def from_dict(cls, d: dict) -> "SourceSpec":
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown data source keys {sorted(unknown)}")
        if "root" not in d:
            raise ValueError("a data source needs a 'root'")
        return cls(**d)


class SSCFrames:
    """The frames of one SemanticKITTI root with ground truth (``.bin``, ``.label``, ``.invalid``).

    ``load(i)`` returns the sample dict described in the module docstring (un-augmented)."""

    def __init__(self, spec: SourceSpec, *, need_labels: bool = True):
        self.spec = spec
        require = ["occupancy"] + (["label", "invalid"] if need_labels else [])
        self.frames = list_frames(spec.root, spec.split, spec.sequences, require=require)
        # a slice of the sorted frames: e.g. the base on frames [0, 60), its refiner on [60, ...)
        self.frames = self.frames[spec.first : None if spec.limit is None else spec.first + spec.limit]
        if not self.frames:
            raise ValueError(f"no frames under {spec.root} (split {spec.split!r}, sequences {spec.sequences})")
        self.need_labels = need_labels
        if spec.base_predictions is not None:
            missing = [
                f.key
                for f in self.frames
                if not any(p.exists() for p in base_prediction_paths(spec.base_predictions, f))
            ]
            if missing:
                raise FileNotFoundError(
                    f"{len(missing)} frames of {spec.root} have no base prediction under "
                    f"{spec.base_predictions} (first: {missing[:5]}); run `gssc dump-base` first"
                )

    def __len__(self) -> int:
        return len(self.frames)

    def load(self, index: int) -> dict:
        frame = self.frames[index]
        sample: dict = {"key": frame.key, "occupancy": read_bits(frame.occupancy_path)}
        if self.need_labels:
            labels = raw_to_train(read_labels(frame.label_path), source=str(frame.label_path))
            if self.spec.ignore_invalid:
                labels = np.where(read_bits(frame.invalid_path), np.uint8(IGNORE_INDEX), labels)
            sample["labels"] = labels
        if self.spec.base_predictions is not None:
            sample["base_labels"] = read_base_prediction(self.spec.base_predictions, frame)
        return sample


def _mix(*values: int) -> int:
    """A stable 63-bit seed from integers (no Python hash randomisation)."""
    return int(np.random.SeedSequence(list(values)).generate_state(2, dtype=np.uint32).view(np.uint64)[0] >> 1)


class SampleOrder:
    """Maps a global sample position ``p`` of the run to ``(source, frame index)``.

    Without weights the pool is the concatenation of its sources, visited in a fresh permutation per
    epoch. With weights each position draws its source with probability ∝ weight and takes that
    source's next frame in its own per-epoch permutation (positions counted per source)."""

    def __init__(self, sizes: Sequence[int], weights: Sequence[float] | None, seed: int):
        self.sizes = [int(s) for s in sizes]
        self.seed = int(seed)
        if weights is not None:
            w = np.asarray(weights, dtype=np.float64)
            if w.shape != (len(self.sizes),) or np.any(w < 0) or w.sum() <= 0:
                raise ValueError(f"source weights must be {len(self.sizes)} non-negative numbers, got {list(weights)}")
            self.weights = w / w.sum()
        else:
            self.weights = None
        self._offsets = np.cumsum([0] + self.sizes)
        self._perm_cache: dict[tuple[int, int], np.ndarray] = {}

    def _perm(self, source: int, epoch: int, n: int) -> np.ndarray:
        key = (source, epoch)
        if key not in self._perm_cache:
            if len(self._perm_cache) > 64:
                self._perm_cache.clear()
            self._perm_cache[key] = np.random.default_rng(_mix(self.seed, source, epoch)).permutation(n)
        return self._perm_cache[key]

    def __call__(self, position: int) -> tuple[int, int]:
        if self.weights is None:
            total = int(self._offsets[-1])
            epoch, offset = divmod(int(position), total)
            flat = int(self._perm(len(self.sizes), epoch, total)[offset])  # key past every source id
            source = int(np.searchsorted(self._offsets, flat, side="right") - 1)
            return source, flat - int(self._offsets[source])
        rng = np.random.default_rng(_mix(self.seed, 7, int(position)))
        source = int(rng.choice(len(self.sizes), p=self.weights))
        # the frame comes from this source's per-epoch permutation indexed by the global position,
        # so no count of earlier draws is needed and any position is computable on its own
        n = self.sizes[source]
        epoch, offset = divmod(int(position), n)
        return source, int(self._perm(source, epoch, n)[offset])


class TrainingPool:
    """A pool over one or more sources with deterministic per-position augmentation.

    ``pool.sample(position)`` loads the frame :class:`SampleOrder` assigns to ``position``, crops
    it to ``crop_xy`` (random window) if set, and applies a random D4 element (flips x/y, rot90)
    to every grid consistently. The randomness is drawn from a generator seeded by
    (seed, position)."""

    def __init__(
        self,
        sources: Sequence[SourceSpec],
        *,
        seed: int = 42,
        crop_xy: tuple[int, int] | None = None,
        flips: bool = True,
        rot90: bool = True,
        need_labels: bool = True,
        weighted: bool = False,
        crop_around_occupied: bool = False,
    ):
        if not sources:
            raise ValueError("a training pool needs at least one data source")
        self.sources = [SSCFrames(s, need_labels=need_labels) for s in sources]
        weights = [s.weight for s in sources] if weighted else None
        self.order = SampleOrder([len(s) for s in self.sources], weights, seed)
        self.seed = int(seed)
        self.crop_xy = tuple(crop_xy) if crop_xy is not None else None
        if self.crop_xy is not None and rot90 and self.crop_xy[0] != self.crop_xy[1]:
            raise ValueError(f"rot90 augmentation needs a square crop, got {self.crop_xy}")
        self.flips, self.rot90 = flips, rot90
        self.crop_around_occupied = crop_around_occupied
        log.info("training pool: %s frames from %d source(s)", [len(s) for s in self.sources], len(self.sources))

    def __len__(self) -> int:
        return sum(len(s) for s in self.sources)

    def sample(self, position: int) -> dict:
        source, index = self.order(position)
        sample = self.sources[source].load(index)
        rng = np.random.default_rng(_mix(self.seed, 11, int(position)))
        if self.crop_xy is not None:
            sample = random_crop_xy(sample, self.crop_xy, rng, around_occupied=self.crop_around_occupied)
        element = random_d4_element(rng, flips=self.flips, rot90=self.rot90)
        if element:
            sample = apply_to_sample(sample, element)
        sample["d4_element"] = element
        return sample

    def batch(self, positions: Sequence[int]) -> dict:
        """Stack the samples at ``positions``: grids gain a leading batch axis, keys become a list."""
        samples = [self.sample(p) for p in positions]
        out: dict = {}
        for key in samples[0]:
            values = [s[key] for s in samples]
            out[key] = np.stack(values) if isinstance(values[0], np.ndarray) else values
        return out


def sample_seed(seed: int, *values: int) -> int:
    """Public form of the stable seed mixer (per-step / per-sample generators of the trainer)."""
    return _mix(seed, *values)
