"""A small SemanticKITTI root with simple structure, for trainer tests and smoke runs.

Each frame: a road slab, a few boxes of random classes, the sweep = a random subset of the
occupied voxels, nothing invalid, and a "base prediction" that drops some boxes (``.npy`` layout).
Not a training set for real models: use ``gssc synth`` for that."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from models.semkitti import GRID_SHAPE, train_to_raw, write_bits, write_labels


def write_toy_root(root: str | Path, frames: int = 2, seed: int = 0, sequence: str = "00") -> Path:
    """Write ``frames`` frames under ``root/sequences/<sequence>/voxels`` and base predictions under
    ``root/base_predictions/<sequence>/NNNNNN_pred.npy``. Returns ``root``."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    vdir = root / "sequences" / sequence / "voxels"
    pdir = root / "base_predictions" / sequence
    vdir.mkdir(parents=True, exist_ok=True)
    pdir.mkdir(parents=True, exist_ok=True)
    for i in range(frames):
        labels = np.zeros(GRID_SHAPE, np.uint8)
        labels[:, :, 2] = 9
        base = labels.copy()
        for _ in range(40):
            x, y = rng.integers(0, 250, size=2)
            c = int(rng.integers(1, 20))
            labels[x : x + 4, y : y + 4, 3:6] = c
            base[x : x + 4, y : y + 4, 3:6] = c if rng.random() < 0.7 else 0
        fid = f"{i:06d}"
        write_labels(vdir / f"{fid}.label", train_to_raw(labels))
        write_bits(vdir / f"{fid}.bin", (labels > 0) & (rng.random(GRID_SHAPE) < 0.5))
        write_bits(vdir / f"{fid}.invalid", np.zeros(GRID_SHAPE, bool))
        np.save(pdir / f"{fid}_pred.npy", base)
    return root
