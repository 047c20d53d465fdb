"""The rare-class object bank and pasting (docs/method.md, "PS3 synthetic data").

Bank: connected components (26-connectivity, 5 to 10,000 voxels) of the rare classes in label grids
(real labelled scans voxelised, and synthetic scenes). Pasting: per scene the rare classes are visited
in a fixed order; each is pasted toward a minimum voxel count under one shared paste budget. A paste
must fit the grid, overwrite no other class (every target voxel is empty) and rest on a drivable
surface (road or parking directly under every voxel of the object's lowest layer).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Iterable, Sequence

import cc3d
import numpy as np

from models.semkitti import GRID_SHAPE, RAW_TO_TRAIN, read_point_labels, read_scan
from models.synthesis.scenes import DRIVABLE_CLASSES

log = logging.getLogger(__name__)

# docs/method.md, "PS3 synthetic data": bicycle, motorcycle, truck, other-vehicle, person, bicyclist,
# motorcyclist, trunk — the fixed visiting order.
RARE_CLASSES: tuple[int, ...] = (2, 3, 4, 5, 6, 7, 8, 16)
MIN_COMPONENT_VOXELS: int = 5
MAX_COMPONENT_VOXELS: int = 10_000


@dataclasses.dataclass
class ObjectInstance:
    """One bank entry: ``mask`` bool [a, b, c] (cropped to its bounding box), its class and source."""

    cls: int
    mask: np.ndarray
    source: str

    @property
    def voxels(self) -> int:
        return int(self.mask.sum())


@dataclasses.dataclass
class ObjectBank:
    """Rare-class instances by class (train id -> list of :class:`ObjectInstance`)."""

    instances: dict[int, list[ObjectInstance]] = dataclasses.field(default_factory=dict)

    def add(self, inst: ObjectInstance) -> None:
        self.instances.setdefault(inst.cls, []).append(inst)

    def counts(self) -> dict[int, int]:
        return {c: len(v) for c, v in sorted(self.instances.items())}

    def __len__(self) -> int:
        return sum(len(v) for v in self.instances.values())

    def save(self, path: str | Path) -> None:
        arrays, meta = {}, []
        for i, inst in enumerate(inst for c in sorted(self.instances) for inst in self.instances[c]):
            arrays[f"m{i}"] = np.packbits(inst.mask.ravel())
            meta.append((inst.cls, *inst.mask.shape, inst.source))
        np.savez_compressed(path, meta=np.array(meta, dtype=object), **arrays)

    @classmethod
    def load(cls, path: str | Path) -> "ObjectBank":
        data = np.load(path, allow_pickle=True)
        bank = cls()
        for i, (c, a, b, d, source) in enumerate(data["meta"]):
            n = int(a) * int(b) * int(d)
            mask = np.unpackbits(data[f"m{i}"])[:n].reshape(int(a), int(b), int(d)).astype(bool)
            bank.add(ObjectInstance(int(c), mask, str(source)))
        return bank


def extract_instances(
    labels: np.ndarray,
    source: str,
    classes: Sequence[int] = RARE_CLASSES,
    min_voxels: int = MIN_COMPONENT_VOXELS,
    max_voxels: int = MAX_COMPONENT_VOXELS,
) -> list[ObjectInstance]:
    """Connected components (26-connectivity) of each class in ``labels`` (uint8 train ids [X, Y, Z])
    with ``min_voxels`` <= size <= ``max_voxels`` -> cropped instances."""
    labels = np.asarray(labels)
    if labels.ndim != 3:
        raise ValueError(f"labels must be [X, Y, Z], got shape {labels.shape}")
    out = []
    for c in classes:
        mask = labels == c
        if not mask.any():
            continue
        comp, n = cc3d.connected_components(mask, connectivity=26, return_N=True)
        if n == 0:
            continue
        sizes = np.bincount(comp.ravel(), minlength=n + 1)
        for cid, box in enumerate(cc3d.statistics(comp)["bounding_boxes"]):
            if cid == 0 or not (min_voxels <= sizes[cid] <= max_voxels):
                continue
            crop = comp[box] == cid
            out.append(ObjectInstance(int(c), crop, source))
    return out


def voxelise_labelled_scan(points: np.ndarray, semantic_raw: np.ndarray, version: str = "v1.1") -> np.ndarray:
    """A labelled scan -> uint8 train-id grid [256, 256, 32]: each voxel takes the most frequent train
    class of its points (unlabelled / ignored points dropped)."""
    from models.semkitti import GRID_MIN_M, VOXEL_SIZE_M

    train = RAW_TO_TRAIN[np.asarray(semantic_raw).astype(np.int64)]
    keep = (train != 0) & (train != 255)
    xyz = points[keep, :3].astype(np.float32)
    idx = np.floor((xyz - np.asarray(GRID_MIN_M, np.float32)) / np.float32(VOXEL_SIZE_M)).astype(np.int64)
    if version == "v1.0":
        idx[:, 2] += 1
    ok = np.all((idx >= 0) & (idx < np.asarray(GRID_SHAPE)), axis=1)
    idx, cls = idx[ok], train[keep][ok].astype(np.int64)
    flat = (idx[:, 0] * GRID_SHAPE[1] + idx[:, 1]) * GRID_SHAPE[2] + idx[:, 2]
    # majority vote per voxel: sort by (voxel, class) and count runs
    order = np.lexsort((cls, flat))
    flat, cls = flat[order], cls[order]
    key = flat * 20 + cls
    uniq, counts = np.unique(key, return_counts=True)
    vox, vcls = uniq // 20, uniq % 20
    best = np.lexsort((-counts, vox))  # per voxel, the largest count first
    vox_sorted = vox[best]
    first = np.r_[True, vox_sorted[1:] != vox_sorted[:-1]]
    grid = np.zeros(int(np.prod(GRID_SHAPE)), dtype=np.uint8)
    grid[vox_sorted[first]] = vcls[best][first].astype(np.uint8)
    return grid.reshape(GRID_SHAPE)


def real_label_grids(real_root: str | Path) -> list[tuple[str, np.ndarray]]:
    """Every labelled scan (velodyne + labels) under a SemanticKITTI root -> [(key, train-id grid)]."""
    out = []
    for scan in sorted(Path(real_root).glob("sequences/*/velodyne/*.bin")):
        label = scan.parent.parent / "labels" / f"{scan.stem}.label"
        if not label.exists():
            continue
        pts = read_scan(scan)
        sem, _ = read_point_labels(label, num_points=pts.shape[0])
        out.append((f"real:{scan.parent.parent.name}/{scan.stem}", voxelise_labelled_scan(pts, sem)))
    return out


def build_bank(grids: Iterable[tuple[str, np.ndarray]]) -> ObjectBank:
    """Bank of every rare-class component of the given (source, train-id grid) pairs."""
    bank = ObjectBank()
    for source, labels in grids:
        for inst in extract_instances(labels, source):
            bank.add(inst)
    log.info("object bank: %s", bank.counts())
    return bank


def _orient(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random rotation by k·90° about z and a random mirror, so pasted instances vary."""
    mask = np.rot90(mask, int(rng.integers(4)), axes=(0, 1))
    if rng.random() < 0.5:
        mask = mask[::-1]
    return np.ascontiguousarray(mask)


def can_paste(labels: np.ndarray, mask: np.ndarray, x: int, y: int, z: int) -> bool:
    """The paste constraints (docs/method.md, "PS3 synthetic data") for ``mask`` (bool [a, b, c]) with
    its min corner at (x, y, z): fits the grid, every target voxel is empty, and every voxel of its
    lowest layer rests on road or parking (the voxel directly below is drivable)."""
    a, b, c = mask.shape
    X, Y, Z = labels.shape
    if x < 0 or y < 0 or z < 1 or x + a > X or y + b > Y or z + c > Z:
        return False
    target = labels[x : x + a, y : y + b, z : z + c]
    if (target[mask] != 0).any():
        return False
    bottom = mask[:, :, 0]
    if not bottom.any():
        return False
    below = labels[x : x + a, y : y + b, z - 1]
    return bool(np.isin(below[bottom], DRIVABLE_CLASSES).all())


@dataclasses.dataclass
class PasteReport:
    """Voxels pasted per class and instances pasted, in visiting order."""

    voxels: dict[int, int]
    instances: dict[int, int]
    budget_left: int


def paste_rare_objects(
    labels: np.ndarray,
    bank: ObjectBank,
    rng: np.random.Generator,
    min_voxels: dict[int, int],
    budget_voxels: int,
    order: Sequence[int] = RARE_CLASSES,
    attempts: int = 40,
) -> tuple[np.ndarray, PasteReport]:
    """Paste bank instances into a copy of ``labels`` (uint8 train ids [X, Y, Z]).

    Classes are visited in ``order``; a class with fewer than ``min_voxels[c]`` voxels in the scene
    gets instances pasted until it reaches that count, the shared ``budget_voxels`` runs out, or
    ``attempts`` placements in a row fail. A placement draws a random instance and orientation and a
    random drivable column, and puts the object's lowest layer right above the ground there."""
    out = np.array(labels, dtype=np.uint8, copy=True)
    X, Y, Z = out.shape
    budget = int(budget_voxels)
    pasted_vox = {c: 0 for c in order}
    pasted_inst = {c: 0 for c in order}
    drivable = np.isin(out, DRIVABLE_CLASSES)
    # the top drivable voxel of each column: where an object can stand
    col_has = drivable.any(axis=2)
    top = Z - 1 - np.argmax(drivable[:, :, ::-1], axis=2)
    cols = np.argwhere(col_has)
    for c in order:
        pool = bank.instances.get(c, [])
        if not pool or c not in min_voxels or cols.size == 0:
            continue
        have = int((out == c).sum())
        fails = 0
        while have < min_voxels[c] and fails < attempts:
            inst = pool[int(rng.integers(len(pool)))]
            if inst.voxels > budget:
                fails += 1
                continue
            mask = _orient(inst.mask, rng)
            bottom_cells = np.argwhere(mask[:, :, 0])
            cx, cy = cols[int(rng.integers(len(cols)))]
            bx, by = bottom_cells[int(rng.integers(len(bottom_cells)))]
            x, y = int(cx - bx), int(cy - by)
            z = int(top[cx, cy]) + 1
            if not can_paste(out, mask, x, y, z):
                fails += 1
                continue
            view = out[x : x + mask.shape[0], y : y + mask.shape[1], z : z + mask.shape[2]]
            view[mask] = c
            n = int(mask.sum())
            have += n
            budget -= n
            pasted_vox[c] += n
            pasted_inst[c] += 1
            fails = 0
    return out, PasteReport(voxels=pasted_vox, instances=pasted_inst, budget_left=budget)
