"""Scene filters of PS³ (docs/method.md, "PS3 synthetic data"): occupancy ratio, structure,
gravity-consistent vertical layout, and the Jensen–Shannon divergence of the class histogram to a corpus
prior (tau = 0.35), keeping the lowest-divergence half of the survivors.

Definitions chosen here (the paper gives the criteria, not their formulas):
- occupancy ratio = occupied voxels / all voxels, kept in [0.02, 0.12];
- structure: road present plus at least one further structural (static) class;
- gravity: every 26-connected component of non-ground occupied voxels has a voxel resting on the
  ground (the voxel below is a ground class, or it lies in layer 0), for at least 99 % of those
  voxels, and no ground voxel lies above a non-ground voxel of its column;
- divergence: base-2 Jensen–Shannon divergence (0..1) between the histograms of the 19 non-empty
  classes, each normalised to sum 1.
"""

from __future__ import annotations

import dataclasses

import cc3d
import numpy as np

from models.semkitti import CLASS_VOXEL_COUNTS
from models.synthesis.scenes import GROUND_CLASSES, ROAD

OCCUPANCY_RANGE: tuple[float, float] = (0.02, 0.12)
JS_TAU: float = 0.35
STRUCTURAL_CLASSES: tuple[int, ...] = (10, 11, 12, 13, 14, 15, 16, 17, 18, 19)  # static classes besides road
SUPPORTED_FRACTION: float = 0.99


def occupancy_ratio(labels: np.ndarray) -> float:
    return float((np.asarray(labels) > 0).mean())


def has_structure(labels: np.ndarray) -> bool:
    present = np.bincount(np.asarray(labels).ravel(), minlength=20) > 0
    return bool(present[ROAD] and present[list(STRUCTURAL_CLASSES)].any())


def gravity_consistent(labels: np.ndarray, supported_fraction: float = SUPPORTED_FRACTION) -> bool:
    """See the module docstring. ``labels`` uint8 train ids [X, Y, Z]."""
    labels = np.asarray(labels)
    ground = np.isin(labels, GROUND_CLASSES)
    things = (labels > 0) & ~ground
    if not things.any():
        return True
    # no ground above an object in the same column: the lowest object voxel is above the highest ground
    z = np.arange(labels.shape[2])
    lowest_thing = np.where(things, z, labels.shape[2]).min(axis=2)
    highest_ground = np.where(ground, z, -1).max(axis=2)
    if (highest_ground > lowest_thing).any():
        return False
    rests = np.zeros_like(things)
    rests[:, :, 0] = things[:, :, 0]
    rests[:, :, 1:] = things[:, :, 1:] & ground[:, :, :-1]
    comp = cc3d.connected_components(things, connectivity=26)
    sizes = np.bincount(comp.ravel())
    supported_ids = np.unique(comp[rests])
    supported = sizes[supported_ids[supported_ids > 0]].sum()
    return bool(supported >= supported_fraction * things.sum())


def class_histogram(labels: np.ndarray) -> np.ndarray:
    """float64 [20] voxel counts per train id."""
    return np.bincount(np.asarray(labels).ravel(), minlength=20)[:20].astype(np.float64)


def js_divergence(hist: np.ndarray, prior: np.ndarray = CLASS_VOXEL_COUNTS) -> float:
    """Base-2 Jensen–Shannon divergence of the non-empty class distributions (classes 1..19)."""
    p = np.asarray(hist, dtype=np.float64)[1:20]
    q = np.asarray(prior, dtype=np.float64)[1:20]
    if p.sum() <= 0:
        return 1.0
    p, q = p / p.sum(), q / q.sum()
    m = 0.5 * (p + q)

    def kl(a, b):
        nz = a > 0
        return float(np.sum(a[nz] * np.log2(a[nz] / b[nz])))

    return 0.5 * kl(p, m) + 0.5 * kl(q, m)


@dataclasses.dataclass
class FilterVerdict:
    occupancy: float
    structure: bool
    gravity: bool
    divergence: float

    def passes(self, tau: float = JS_TAU, occupancy_range: tuple[float, float] = OCCUPANCY_RANGE) -> bool:
        lo, hi = occupancy_range
        return lo <= self.occupancy <= hi and self.structure and self.gravity and self.divergence <= tau


def judge(labels: np.ndarray, prior: np.ndarray = CLASS_VOXEL_COUNTS) -> FilterVerdict:
    return FilterVerdict(
        occupancy=occupancy_ratio(labels),
        structure=has_structure(labels),
        gravity=gravity_consistent(labels),
        divergence=js_divergence(class_histogram(labels), prior),
    )


def select_scenes(verdicts: list[FilterVerdict], tau: float = JS_TAU) -> list[int]:
    """Indices kept by the PS³ filter: pass every check, then the lowest-divergence half (at least
    one when any passes), in ascending divergence order."""
    passing = [i for i, v in enumerate(verdicts) if v.passes(tau)]
    passing.sort(key=lambda i: verdicts[i].divergence)
    if not passing:
        return []
    return passing[: max(1, len(passing) // 2)]
