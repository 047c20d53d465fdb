"""Trivial rules every SSC number is checked against: what a model must clearly beat to have learned.

- :func:`all_road`: every voxel of the input sweep labelled road, everything else empty.
- :class:`HeightBandRule`: the input sweep copied, each occupied voxel labelled with the one class of
  its height band (z layer). The class of a layer is fitted on a *validation* set: the most frequent
  occupied class among the observed voxels of that layer (a layer without observations takes the
  class of the nearest layer that has some, the lower one on a tie). It is the best rule of this kind
  for the fitting data, and it never fills a voxel the sweep did not observe.
- :func:`empty_base`: the all-empty base prediction, the input of the ablation "the same refiner on an
  empty base" (a refiner that scores the same on it as on its base does not use its base).
- :func:`trivial_predictions`: the trivial rules on one sweep; :func:`ablation_prediction`: that
  ablation run through a refinement pipeline.

All take and return ``[X, Y, Z]`` grids of train ids (uint8) or occupancy (bool).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Iterable

import numpy as np

from models.semkitti import CLASS_NAMES, NUM_CLASSES

ROAD = 9
# the height-band rule fitted on the validation seed (`gssc fit-bands`)
DEFAULT_BANDS = Path(__file__).resolve().parent / "configs" / "baselines" / "height_bands.json"


def all_road(occupancy: np.ndarray) -> np.ndarray:
    """Label every observed voxel road (train id 9)."""
    occupancy = np.asarray(occupancy, dtype=bool)
    return np.where(occupancy, np.uint8(ROAD), np.uint8(0)).astype(np.uint8)


def empty_base(shape) -> np.ndarray:
    """The all-empty base prediction (train id 0 everywhere)."""
    return np.zeros(tuple(shape), dtype=np.uint8)


@dataclasses.dataclass
class HeightBandRule:
    """One class per z layer for the observed voxels. ``classes``: train id per layer (len = Z)."""

    classes: list[int]
    fitted_on: str = ""

    def __post_init__(self):
        self.classes = [int(c) for c in self.classes]
        if not self.classes or any(not 1 <= c < NUM_CLASSES for c in self.classes):
            raise ValueError(f"height-band classes must be occupied train ids 1..{NUM_CLASSES - 1}, got {self.classes}")

    def __call__(self, occupancy: np.ndarray) -> np.ndarray:
        occupancy = np.asarray(occupancy, dtype=bool)
        if occupancy.ndim != 3 or occupancy.shape[2] != len(self.classes):
            raise ValueError(f"the rule has {len(self.classes)} layers, the grid is {occupancy.shape}")
        band = np.asarray(self.classes, dtype=np.uint8)[None, None, :]
        return np.where(occupancy, band, np.uint8(0)).astype(np.uint8)

    @classmethod
    def fit(cls, pairs: Iterable[tuple[np.ndarray, np.ndarray]], *, fitted_on: str = "") -> "HeightBandRule":
        """Fit on (occupancy bool [X, Y, Z], labels uint8 train ids, 255 ignored) pairs."""
        counts = None
        for occupancy, labels in pairs:
            occupancy = np.asarray(occupancy, dtype=bool)
            labels = np.asarray(labels)
            if counts is None:
                counts = np.zeros((occupancy.shape[2], NUM_CLASSES), dtype=np.int64)
            keep = occupancy & (labels > 0) & (labels < NUM_CLASSES)
            z = np.nonzero(keep)[2]
            np.add.at(counts, (z, labels[keep].astype(np.int64)), 1)
        if counts is None or counts.sum() == 0:
            raise ValueError("no observed occupied voxel to fit the height bands on")
        has = counts.sum(axis=1) > 0
        layers = np.nonzero(has)[0]
        classes = []
        for z in range(counts.shape[0]):
            src = z if has[z] else int(layers[np.argmin(np.abs(layers - z) * 2 + (layers > z))])
            classes.append(int(np.argmax(counts[src])))
        return cls(classes=classes, fitted_on=fitted_on)

    def to_dict(self) -> dict:
        return {"classes": self.classes, "names": [CLASS_NAMES[c] for c in self.classes], "fitted_on": self.fitted_on}

    @classmethod
    def from_dict(cls, d: dict) -> "HeightBandRule":
        return cls(classes=list(d["classes"]), fitted_on=str(d.get("fitted_on", "")))

    @classmethod
    def read(cls, path) -> "HeightBandRule":
        with open(path) as fh:
            return cls.from_dict(json.load(fh))


def trivial_predictions(occupancy: np.ndarray, bands: HeightBandRule | None) -> dict[str, np.ndarray]:
    """The trivial rules on one sweep (``occupancy`` bool ``[X, Y, Z]``): ``trivial_all_road`` and (with
    a fitted rule) ``trivial_height_bands``, each uint8 train ids ``[X, Y, Z]``."""
    out = {"trivial_all_road": all_road(occupancy)}
    if bands is not None:
        out["trivial_height_bands"] = bands(occupancy)
    return out


def ablation_prediction(pipe, occupancy: np.ndarray) -> np.ndarray:
    """The refiner of ``pipe`` (a ``RefinementPipeline``) at N = 1 on an all-empty base prediction (its
    BEV empty too): uint8 train ids ``[X, Y, Z]`` for ``occupancy`` bool ``[X, Y, Z]``."""
    return pipe(occupancy=occupancy, base_labels=empty_base(occupancy.shape), steps=1, tta="none").labels
