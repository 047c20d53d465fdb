"""Point-level scoring of a dense prediction at the labelled points of real scans.

Real SemanticKITTI voxel ground truth is not always at hand (and a model trained on synthetic data is
best judged where real labels exist): every labelled LiDAR point takes the label of the voxel it
falls in, and is compared with its own semantic label.

- a point's voxel: ``floor((xyz - (0, -25.6, -2.0)) / 0.2)`` in float32, in the grid convention of
  the prediction (``"v1.0"`` adds 1 to z, as the SSC v1.0 files do; ``"v1.1"`` does not); points
  outside the grid are not scored (counted in ``points_outside``);
- the official label map applies to the point's semantic id (low 16 bits): unlabelled (0), outlier
  and every id that maps to no class are ignored;
- one confusion matrix over all scans (rows prediction, columns ground truth, train ids); IoU per
  class 1..19, and the mIoU over the classes present in the ground truth of the scored points. A
  point predicted empty counts against its class (a false negative).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from models.geometry import voxel_indices
from models.semkitti import CLASS_NAMES, GRID_SHAPE, IGNORE_INDEX, NUM_CLASSES, RAW_TO_TRAIN


def point_voxels(points: np.ndarray, version: str = "v1.1", grid_shape=GRID_SHAPE) -> tuple[np.ndarray, np.ndarray]:
    """-> (flat voxel index [M] int64, point index [M] int64) of the points that fall inside the grid."""
    i, which = voxel_indices(points, version=version, grid_shape=tuple(grid_shape))
    flat = (i[:, 0] * grid_shape[1] + i[:, 1]) * grid_shape[2] + i[:, 2]
    return flat, which


class PointConfusion:
    """Point-level confusion over scans (rows = prediction, columns = ground truth, train ids)."""

    def __init__(self):
        self.matrix = np.zeros((NUM_CLASSES, NUM_CLASSES), dtype=np.int64)
        self.scans = 0
        self.points_scored = 0
        self.points_ignored = 0
        self.points_outside = 0

    def add(self, prediction: np.ndarray, points: np.ndarray, semantic_raw: np.ndarray, version: str = "v1.1") -> None:
        """``prediction`` uint8 train ids ``[X, Y, Z]``; ``points`` float ``[N, >=3]``;
        ``semantic_raw`` the points' raw semantic ids ``[N]`` (the low 16 bits of a ``.label``)."""
        prediction = np.asarray(prediction)
        semantic_raw = np.asarray(semantic_raw).astype(np.int64)
        if semantic_raw.shape[0] != np.asarray(points).shape[0]:
            raise ValueError(f"{semantic_raw.shape[0]} labels for {np.asarray(points).shape[0]} points")
        if prediction.ndim != 3 or prediction.max(initial=0) >= NUM_CLASSES:
            raise ValueError(f"prediction must be train ids 0..{NUM_CLASSES - 1} [X, Y, Z], got {prediction.shape}")
        flat, which = point_voxels(points, version, prediction.shape)
        target = RAW_TO_TRAIN[np.clip(semantic_raw[which], 0, RAW_TO_TRAIN.size - 1)]
        target = np.where(semantic_raw[which] >= RAW_TO_TRAIN.size, IGNORE_INDEX, target)
        scored = (target != IGNORE_INDEX) & (target != 0)
        pred = prediction.reshape(-1)[flat[scored]].astype(np.int64)
        t = target[scored].astype(np.int64)
        self.matrix += np.bincount(pred * NUM_CLASSES + t, minlength=NUM_CLASSES**2).reshape(NUM_CLASSES, NUM_CLASSES)
        self.scans += 1
        self.points_scored += int(scored.sum())
        self.points_ignored += int((~scored).sum())
        self.points_outside += int(semantic_raw.shape[0] - which.size)

    def scores(self) -> dict:
        """Percent: ``per_class`` IoU (None for a class absent from the ground truth), ``miou`` over
        the present classes, ``present`` (names), ``accuracy`` (share of points given their class)."""
        m = self.matrix
        tp = np.diag(m).astype(np.float64)
        gt = m.sum(axis=0).astype(np.float64)
        pr = m.sum(axis=1).astype(np.float64)
        union = gt + pr - tp
        per_class, present = {}, []
        for c in range(1, NUM_CLASSES):
            if gt[c] > 0:
                per_class[CLASS_NAMES[c]] = 100.0 * tp[c] / union[c]
                present.append(CLASS_NAMES[c])
            else:
                per_class[CLASS_NAMES[c]] = None
        vals = [v for v in per_class.values() if v is not None]
        return {
            "miou": float(np.mean(vals)) if vals else 0.0,
            "per_class": per_class,
            "present": present,
            "accuracy": 100.0 * float(tp[1:].sum() / max(gt[1:].sum(), 1)),
            "scans": self.scans,
            "points_scored": self.points_scored,
            "points_ignored": self.points_ignored,
            "points_outside": self.points_outside,
        }


@dataclasses.dataclass
class LabelledScan:
    """A real scan with point labels and the voxel files of its frame."""

    key: str
    points: np.ndarray
    semantic: np.ndarray
    occupancy: np.ndarray  # the frame's voxels/*.bin in the convention it was read in


def labelled_scans(root, *, version: str = "v1.1") -> list[LabelledScan]:
    """Every frame under ``root`` with ``velodyne/*.bin``, ``labels/*.label`` and ``voxels/*.bin``.
    ``version="v1.1"`` shifts a v1.0 root's ``.bin`` one voxel down (``g[:, :, :-1] = g[:, :, 1:]``)
    so models trained in the v1.1 convention see their own convention; ``"v1.0"`` keeps the file."""
    from pathlib import Path

    from models.semkitti import read_bits, read_point_labels, read_scan

    out = []
    for seq_dir in sorted((Path(root) / "sequences").iterdir()):
        for scan_path in sorted((seq_dir / "velodyne").glob("*.bin")):
            fid = scan_path.stem
            label_path = seq_dir / "labels" / f"{fid}.label"
            vox_path = seq_dir / "voxels" / f"{fid}.bin"
            if not (label_path.exists() and vox_path.exists()):
                continue
            points = read_scan(scan_path)
            semantic, _ = read_point_labels(label_path, points.shape[0])
            occ = read_bits(vox_path)
            if version == "v1.1":
                shifted = np.zeros_like(occ)
                shifted[:, :, :-1] = occ[:, :, 1:]
                occ = shifted
            out.append(LabelledScan(f"{seq_dir.name}/{fid}", points, semantic, occ))
    return out
