"""The real SemanticKITTI sample (``data/real/semantickitti_sample_v1.0``): scans, poses, targets.

docs/method.md ("Real scans") holds the facts this module relies on; in short:

- **Frames.** ``poses.txt`` line i is P_i (cam0 of frame i -> the world), ``Tr`` maps Velodyne -> cam0.
  A point of scan j moves into scan i's Velodyne frame by ``inv(Tr) · inv(P_i) · P_j · Tr``
  (:func:`relative_transform`); scan j's sensor origin in frame i is that matrix's translation.
- **Input sweep** (:func:`input_sweep`): points whose semantic id is not 0, voxelised the v1.0 way (the
  +1 voxel z shift) or in the corrected v1.1 convention the bundled models use.
- **Accumulated targets** (:func:`build_target`), SemanticKITTI's voxelizer recipe on the scans at hand:
  1. :func:`accumulate`: each scan's points with 2.5 m <= range <= 70 m (range in its own sensor frame)
     moved into the frame; each voxel takes its most frequent raw label, unlabelled (0) and outlier (1)
     joined into one bin; a voxel whose winner is that bin is empty;
  2. :func:`occluded_from`: line of sight from each voxel's centre to a sensor position through the
     accumulated grid, a 3D DDA over voxel boundaries; the first occupied voxel met occludes (an occupied
     start voxel occludes itself for ``.occluded``, not for ``.invalid``); the walk is visible when it
     leaves the grid or reaches the sensor's voxel first;
  3. :func:`fill_from_above`: a voxel that is not occupied takes the label of the nearest occupied voxel
     above it in its column when every voxel in between (itself included) is empty and seen by no sensor;
  4. invalid: occluded by another voxel from every available sensor position, after the fill.
- **Known region** (:attr:`RealTarget.known`): the voxels a partial target may be scored on: observed by a
  scan (a point fell in it) or not invalid for the partial grid, and not the official ``.invalid`` where the
  frame has one.

Grids are ``[X, Y, Z]`` in the convention asked for (``"v1.1"`` by default, the models' own); the official
v1.0 masks are shifted down one voxel for v1.1 (the top layer, which v1.0 does not hold, is unknown).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Iterable, Sequence

import numba
import numpy as np

from models.geometry import Z_CONVENTIONS, voxelize
from models.semkitti import (
    GRID_MIN_M,
    GRID_SHAPE,
    IGNORE_INDEX,
    RAW_TO_TRAIN,
    VOXEL_SIZE_M,
    read_bits,
    read_point_labels,
    read_scan,
)

SAMPLE_ROOT = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "semantickitti_sample_v1.0"

# the sample's splits (SPEC §11): every choice on validation, the held-out sequence scored once
SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("00", "01", "02", "03", "04", "06", "07"),
    "val": ("09",),
    "heldout": ("08",),
}
# the frames with a labelled scan and an official sweep with masks
TARGET_FRAMES: tuple[str, ...] = ("000000", "000005")
RANGE_WINDOW_M: tuple[float, float] = (2.5, 70.0)


# ---------------------------------------------------------------------------------------------
# Poses and calibration


def read_poses(path: str | os.PathLike) -> np.ndarray:
    """``poses.txt`` -> float64 ``[N, 4, 4]`` (each line a 3x4 row-major matrix, cam0 -> world)."""
    rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if rows.shape[1] != 12:
        raise ValueError(f"{path}: a pose line holds 12 numbers (3x4 row-major), found {rows.shape[1]}")
    poses = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    poses[:, :3, :4] = rows.reshape(-1, 3, 4)
    return poses


def read_velo_to_cam(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """``velo_to_cam.tsv`` -> ``{sequence: 4x4 Tr}`` (Velodyne -> cam0); ``#`` lines are comments."""
    out = {}
    for line in Path(path).read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        seq, *values = line.split()
        if len(values) != 12:
            raise ValueError(f"{path}: sequence {seq}: Tr needs 12 numbers, found {len(values)}")
        tr = np.eye(4)
        tr[:3, :4] = np.asarray(values, dtype=np.float64).reshape(3, 4)
        out[seq] = tr
    return out


def relative_transform(poses: np.ndarray, tr: np.ndarray, i: int, j: int) -> np.ndarray:
    """4x4 that moves a point of scan ``j``'s Velodyne frame into scan ``i``'s:
    ``inv(Tr) · inv(P_i) · P_j · Tr``."""
    return np.linalg.inv(tr) @ np.linalg.inv(poses[i]) @ poses[j] @ tr


def transform_points(matrix: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """``[N, 3]`` points through a 4x4 rigid transform (float64 arithmetic, float32 result)."""
    xyz = np.asarray(xyz, dtype=np.float64)[:, :3]
    return (xyz @ matrix[:3, :3].T + matrix[:3, 3]).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Grid coordinates


def grid_origin(version: str) -> np.ndarray:
    """Metric position of voxel corner (0, 0, 0): v1.0 layer k holds z in [-2.2 + 0.2k, -2.0 + 0.2k)."""
    if version not in Z_CONVENTIONS:
        raise ValueError(f"unknown z convention {version!r}; choose one of {Z_CONVENTIONS}")
    origin = np.asarray(GRID_MIN_M, dtype=np.float64)
    if version == "v1.0":
        origin = origin - np.array([0.0, 0.0, VOXEL_SIZE_M])
    return origin


def to_voxel_coords(xyz: np.ndarray, version: str) -> np.ndarray:
    """Continuous voxel coordinates (voxel (i, j, k) spans [i, i + 1) ...) of metric points ``[N, 3]``."""
    return (np.asarray(xyz, dtype=np.float64).reshape(-1, 3) - grid_origin(version)) / VOXEL_SIZE_M


def v10_to_v11(grid: np.ndarray, fill=0) -> np.ndarray:
    """A v1.0 grid shifted down one voxel in z; the top layer (not held by v1.0) becomes ``fill``."""
    out = np.full_like(grid, fill)
    out[:, :, :-1] = grid[:, :, 1:]
    return out


def input_sweep(points: np.ndarray, semantic: np.ndarray, version: str = "v1.1") -> np.ndarray:
    """A labelled scan -> its input sweep (bool ``[256, 256, 32]``): the points whose semantic id is not 0
    (SPEC §11; the official v1.0 ``.bin`` plus 1-5 voxels with ``version="v1.0"``)."""
    return voxelize(points, semantic, version=version)


# ---------------------------------------------------------------------------------------------
# Step 1: accumulation

# raw ids -> a dense index for the per-voxel histogram; unlabelled (0) and outlier (1) share bin 0
_RAW_IDS = np.array([r for r in range(RAW_TO_TRAIN.size) if r == 0 or r > 1], dtype=np.int64)


def _raw_bins(raw: np.ndarray) -> np.ndarray:
    lut = np.zeros(RAW_TO_TRAIN.size, dtype=np.int64)
    lut[_RAW_IDS] = np.arange(_RAW_IDS.size)
    raw = np.asarray(raw).astype(np.int64)
    known = (raw >= 0) & (raw < RAW_TO_TRAIN.size)
    return np.where(known, lut[np.clip(raw, 0, RAW_TO_TRAIN.size - 1)], 0)


def accumulate(
    scans: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]],
    *,
    version: str = "v1.1",
    grid_shape: tuple[int, int, int] = GRID_SHAPE,
    range_window: tuple[float, float] = RANGE_WINDOW_M,
) -> np.ndarray:
    """Step 1. ``scans``: ``(xyz [N, 3] in the scan's own sensor frame, raw semantic ids [N], 4x4 into the
    target frame)``. -> raw label per voxel (uint16 ``grid_shape``): the most frequent raw id of the voxel's
    points (a tie to the smaller id), unlabelled and outlier joined as 0 (= empty)."""
    origin = grid_origin(version)
    keys, bins = [], []
    for xyz, raw, matrix in scans:
        xyz = np.asarray(xyz, dtype=np.float32)[:, :3]
        r = np.linalg.norm(xyz.astype(np.float64), axis=1)
        keep = (r >= range_window[0]) & (r <= range_window[1])
        moved = transform_points(matrix, xyz[keep]).astype(np.float64)
        idx = np.floor((moved - origin) / VOXEL_SIZE_M).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.asarray(grid_shape)), axis=1)
        idx = idx[inside]
        keys.append((idx[:, 0] * grid_shape[1] + idx[:, 1]) * grid_shape[2] + idx[:, 2])
        bins.append(_raw_bins(np.asarray(raw)[keep][inside]))
    out = np.zeros(int(np.prod(grid_shape)), dtype=np.uint16)
    if not keys:
        return out.reshape(grid_shape)
    key = np.concatenate(keys)
    b = np.concatenate(bins)
    nb = _RAW_IDS.size
    pair, count = np.unique(key * nb + b, return_counts=True)
    voxel, bin_ = pair // nb, pair % nb
    # per voxel the bin with the most points, a tie to the smaller raw id (the first maximum over the
    # labels in ascending order, as a histogram kept in a sorted map gives it): unlabelled wins its ties
    order = np.lexsort((bin_, -count, voxel))
    voxel, bin_ = voxel[order], bin_[order]
    first = np.ones(voxel.size, dtype=bool)
    first[1:] = voxel[1:] != voxel[:-1]
    out[voxel[first]] = _RAW_IDS[bin_[first]].astype(np.uint16)
    return out.reshape(grid_shape)


# ---------------------------------------------------------------------------------------------
# Step 2: line of sight


@numba.njit(cache=True)
def _walk_occluded(occ, x0, y0, z0, sx, sy, sz, self_occludes):  # pragma: no cover - compiled
    nx, ny, nz = occ.shape
    i, j, k = int(x0), int(y0), int(z0)
    if self_occludes and occ[i, j, k]:
        return True
    si, sj, sk = int(np.floor(sx)), int(np.floor(sy)), int(np.floor(sz))
    ox, oy, oz = x0 + 0.5, y0 + 0.5, z0 + 0.5
    dx, dy, dz = sx - ox, sy - oy, sz - oz
    step_i = 1 if dx > 0 else (-1 if dx < 0 else 0)
    step_j = 1 if dy > 0 else (-1 if dy < 0 else 0)
    step_k = 1 if dz > 0 else (-1 if dz < 0 else 0)
    inf = 1e30
    # the ray parameter t runs over [0, 1] from the voxel centre to the sensor; t_max_* is where the
    # ray crosses the next boundary on each axis, t_delta_* the parameter length of one voxel
    t_delta_i = abs(1.0 / dx) if dx != 0 else inf
    t_delta_j = abs(1.0 / dy) if dy != 0 else inf
    t_delta_k = abs(1.0 / dz) if dz != 0 else inf
    t_max_i = 0.5 * t_delta_i if dx != 0 else inf
    t_max_j = 0.5 * t_delta_j if dy != 0 else inf
    t_max_k = 0.5 * t_delta_k if dz != 0 else inf
    while True:
        if i == si and j == sj and k == sk:
            return False
        if t_max_i <= t_max_j and t_max_i <= t_max_k:
            t = t_max_i
            i += step_i
            t_max_i += t_delta_i
        elif t_max_j <= t_max_k:
            t = t_max_j
            j += step_j
            t_max_j += t_delta_j
        else:
            t = t_max_k
            k += step_k
            t_max_k += t_delta_k
        if t > 1.0:
            return False  # the segment ends inside this voxel's predecessor: the sensor is reached
        if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
            return False
        if i == si and j == sj and k == sk:
            return False
        if occ[i, j, k]:
            return True


@numba.njit(cache=True)
def _occluded_all(occ, sensors, self_occludes, todo):  # pragma: no cover - compiled
    nx, ny, nz = occ.shape
    out = np.zeros(occ.shape, dtype=np.bool_)
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if not todo[i, j, k]:
                    continue
                hidden = True
                for s in range(sensors.shape[0]):
                    if not _walk_occluded(occ, i, j, k, sensors[s, 0], sensors[s, 1], sensors[s, 2], self_occludes):
                        hidden = False
                        break
                out[i, j, k] = hidden
    return out


def occluded_from(
    occupied: np.ndarray,
    sensors_vox: np.ndarray,
    *,
    self_occludes: bool = True,
    where: np.ndarray | None = None,
) -> np.ndarray:
    """Step 2. bool grid: the voxels occluded from **every** sensor position of ``sensors_vox`` (``[S, 3]``
    continuous voxel coordinates, :func:`to_voxel_coords`) by line of sight through ``occupied``.
    ``self_occludes``: an occupied voxel is occluded by itself (``.occluded``); otherwise the walk starts
    past it (``.invalid``). ``where`` limits the work to those voxels (the rest read False)."""
    occ = np.ascontiguousarray(occupied, dtype=np.bool_)
    sensors = np.ascontiguousarray(np.asarray(sensors_vox, dtype=np.float64).reshape(-1, 3))
    if sensors.shape[0] == 0:
        raise ValueError("occlusion needs at least one sensor position")
    todo = np.ones(occ.shape, dtype=np.bool_) if where is None else np.ascontiguousarray(where, dtype=np.bool_)
    return _occluded_all(occ, sensors, bool(self_occludes), todo)


# ---------------------------------------------------------------------------------------------
# Step 3: the fill from above


@numba.njit(cache=True)
def _fill(labels, occupied, unseen):  # pragma: no cover - compiled
    nx, ny, nz = labels.shape
    out = labels.copy()
    filled = np.zeros(labels.shape, dtype=np.bool_)
    for i in range(nx):
        for j in range(ny):
            carry = -1
            for k in range(nz - 1, -1, -1):
                if occupied[i, j, k]:
                    carry = labels[i, j, k]
                elif unseen[i, j, k] and carry >= 0:
                    out[i, j, k] = carry
                    filled[i, j, k] = True
                else:
                    carry = -1
    return out, filled


def fill_from_above(labels: np.ndarray, occupied: np.ndarray, unseen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step 3. Every voxel that is not occupied takes the label of the nearest occupied voxel above it in its
    column, when it and every voxel in between are empty and ``unseen``. -> (labels, filled mask)."""
    return _fill(np.ascontiguousarray(labels), np.ascontiguousarray(occupied, bool), np.ascontiguousarray(unseen, bool))


# ---------------------------------------------------------------------------------------------
# The sample's sequences


@dataclasses.dataclass
class RealTarget:
    """An accumulated voxel target in the asked convention.

    ``labels`` uint8 train ids (255 for voxels whose majority raw id maps to no class); ``invalid`` the
    partial grid's invalid voxels; ``known`` the scoring region (observed by a scan's points or not
    ``invalid``; never the official ``.invalid`` where the frame has one); ``occluded`` occluded from the frame's own sensor position."""

    key: str
    labels: np.ndarray
    invalid: np.ndarray
    occluded: np.ndarray
    known: np.ndarray
    scans: tuple[str, ...]
    filled: int

    def scoring_labels(self) -> np.ndarray:
        """Train ids with every voxel outside the known region set to 255 (ignored)."""
        return np.where(self.known, self.labels, np.uint8(IGNORE_INDEX))


class RealSequence:
    """One sequence of the sample: its labelled scans, poses, ``Tr`` and official voxel files."""

    def __init__(self, root: str | os.PathLike, sequence: str, tr: np.ndarray):
        self.root = Path(root)
        self.sequence = sequence
        self.dir = self.root / "sequences" / sequence
        if not self.dir.is_dir():
            raise FileNotFoundError(f"no sequence {sequence} under {self.root}/sequences")
        self.tr = tr
        self.poses = read_poses(self.dir / "poses.txt")
        self.scan_ids = tuple(
            p.stem
            for p in sorted((self.dir / "velodyne").glob("*.bin"))
            if (self.dir / "labels" / p.name).with_suffix(".label").exists()
        )

    def scan(self, frame_id: str) -> tuple[np.ndarray, np.ndarray]:
        """-> (points float32 ``[N, 4]``, raw semantic ids uint16 ``[N]``)."""
        points = read_scan(self.dir / "velodyne" / f"{frame_id}.bin")
        semantic, _ = read_point_labels(self.dir / "labels" / f"{frame_id}.label", points.shape[0])
        return points, semantic

    def transform(self, frame_id: str, other_id: str) -> np.ndarray:
        """4x4 from scan ``other_id``'s Velodyne frame into ``frame_id``'s."""
        return relative_transform(self.poses, self.tr, int(frame_id), int(other_id))

    def official(self, frame_id: str, version: str = "v1.1") -> dict[str, np.ndarray] | None:
        """The official sweep and masks (``bin``, ``invalid``, ``occluded``) of a frame, in ``version``;
        None when the frame has none. v1.1 shifts them down; the top layer then reads invalid/occluded."""
        vdir = self.dir / "voxels"
        if not (vdir / f"{frame_id}.bin").exists():
            return None
        out = {}
        for kind in ("bin", "invalid", "occluded"):
            g = read_bits(vdir / f"{frame_id}.{kind}")
            out[kind] = g if version == "v1.0" else v10_to_v11(g, fill=kind != "bin")
        return out

    def input_sweep(self, frame_id: str, version: str = "v1.1") -> np.ndarray:
        points, semantic = self.scan(frame_id)
        return input_sweep(points, semantic, version)

    def build_target(
        self, frame_id: str, scan_ids: Sequence[str] | None = None, *, version: str = "v1.1"
    ) -> RealTarget:
        """Steps 1-4 for ``frame_id`` from ``scan_ids`` (default: the frame's scan and the following
        available ones, as SemanticKITTI accumulated the following 70)."""
        if scan_ids is None:
            scan_ids = tuple(s for s in self.scan_ids if int(s) >= int(frame_id))
        if frame_id not in scan_ids:
            raise ValueError(f"{self.sequence}/{frame_id}: the target's own scan must be among its scans")
        scans, sensors = [], []
        for sid in scan_ids:
            points, semantic = self.scan(sid)
            m = self.transform(frame_id, sid)
            scans.append((points[:, :3], semantic, m))
            sensors.append(m[:3, 3])
        raw = accumulate(scans, version=version)
        target = build_from_raw(raw, to_voxel_coords(np.stack(sensors), version))
        official = self.official(frame_id, version)
        # a voxel some scan's points fell in was seen by that scan's beam: its label is measured, whatever the
        # line of sight from its centre says (on a grazing road that line runs through the next road voxels,
        # so nearly every surface voxel reads invalid for a grid of ten nearby positions). Invalid matters for
        # what the partial grid calls empty (or filled): there the answer is unknown
        known = ~target["invalid"] | (raw != 0)
        if official is not None:
            known &= ~official["invalid"].astype(bool)
        if version == "v1.1":
            known[:, :, -1] = False  # v1.0 files say nothing of the top v1.1 layer
        return RealTarget(
            key=f"{self.sequence}/{frame_id}",
            labels=target["labels"],
            invalid=target["invalid"],
            occluded=target["occluded"],
            known=known,
            scans=tuple(scan_ids),
            filled=int(target["filled"].sum()),
        )


def build_from_raw(raw: np.ndarray, sensors_vox: np.ndarray) -> dict[str, np.ndarray]:
    """Steps 2-4 on an accumulated raw-label grid. ``sensors_vox[0]`` is the frame's own position.
    -> ``labels`` (train ids), ``occupied`` (after the fill), ``filled``, ``occluded`` (own position, on the
    filled grid, self-occluding), ``invalid`` (every position, by another voxel, after the fill)."""
    occupied = raw != 0
    unseen = occluded_from(occupied, sensors_vox, self_occludes=True, where=~occupied)
    raw_filled, filled = fill_from_above(raw, occupied, unseen)
    occ_filled = raw_filled != 0
    occluded = occluded_from(occ_filled, sensors_vox[:1], self_occludes=True)
    invalid = occluded_from(occ_filled, sensors_vox, self_occludes=False, where=occluded)
    labels = RAW_TO_TRAIN[raw_filled.astype(np.int64)]
    return {"labels": labels, "occupied": occ_filled, "filled": filled, "occluded": occluded, "invalid": invalid}


def open_sequences(
    split_or_sequences: str | Sequence[str], root: str | os.PathLike = SAMPLE_ROOT
) -> list[RealSequence]:
    """The sequences of a named split (``train``, ``val``, ``heldout``) or a list of sequence names."""
    root = Path(root)
    if isinstance(split_or_sequences, str):
        if split_or_sequences not in SPLITS:
            raise ValueError(f"unknown split {split_or_sequences!r}; choose one of {sorted(SPLITS)}")
        names = SPLITS[split_or_sequences]
    else:
        names = tuple(split_or_sequences)
    calib = root / "velo_to_cam.tsv"
    if not calib.exists():
        raise FileNotFoundError(f"{calib}: the sample's Tr calibration is missing (is {root} the real sample?)")
    trs = read_velo_to_cam(calib)
    missing = [s for s in names if s not in trs]
    if missing:
        raise ValueError(f"{calib} has no Tr for sequences {missing}")
    return [RealSequence(root, s, trs[s]) for s in names]


# ---------------------------------------------------------------------------------------------
# A training root in the SemanticKITTI layout


def write_training_root(
    sequences: Sequence[RealSequence],
    out: str | os.PathLike,
    *,
    version: str = "v1.1",
    progress: bool = True,
) -> list[str]:
    """Write ``out/sequences/SS/voxels/NNNNNN.{bin,label,invalid}`` for every labelled scan: the scan's own
    input sweep, and its target accumulated from **every** labelled scan of its sequence (the ten scans are
    one second of one street: past scans add as much as following ones). ``.invalid`` marks what training
    must ignore: outside the known region, or a voxel whose majority raw id maps to no class. Frames
    already written are kept (the build resumes). -> the keys written."""
    from tqdm import tqdm

    from models.semkitti import train_to_raw, write_bits, write_labels

    jobs = [(s, fid) for s in sequences for fid in s.scan_ids]
    keys = []
    for seq, fid in tqdm(jobs, desc="real targets", unit="scan", disable=not progress):
        vdir = Path(out) / "sequences" / seq.sequence / "voxels"
        vdir.mkdir(parents=True, exist_ok=True)
        keys.append(f"{seq.sequence}/{fid}")
        if (vdir / f"{fid}.invalid").exists():
            continue
        target = seq.build_target(fid, seq.scan_ids, version=version)
        ignore = ~target.known | (target.labels == IGNORE_INDEX)
        labels = np.where(ignore, np.uint8(0), target.labels)
        write_bits(vdir / f"{fid}.bin", seq.input_sweep(fid, version))
        write_labels(vdir / f"{fid}.label", train_to_raw(labels))
        write_bits(vdir / f"{fid}.invalid.tmp", ignore)
        os.replace(vdir / f"{fid}.invalid.tmp", vdir / f"{fid}.invalid")  # the marker of a finished frame
    return keys


def occlusion_agreement(seq: RealSequence, frame_id: str) -> dict:
    """The check of the recipe (SPEC §11) in the official v1.0 convention: occlusion from the frame's own
    position on its accumulated grid against the official ``.occluded``, and the sweep against the ``.bin``."""
    official = seq.official(frame_id, "v1.0")
    if official is None:
        raise ValueError(f"{seq.sequence}/{frame_id} has no official voxel files")
    target = seq.build_target(frame_id, version="v1.0")
    ours, theirs = target.occluded, official["occluded"].astype(bool)
    sweep, binary = seq.input_sweep(frame_id, "v1.0"), official["bin"].astype(bool)
    return {
        "key": target.key,
        "scans": list(target.scans),
        "agreement": float((ours == theirs).mean()),
        "visible": float((~ours).mean()),
        "official_visible": float((~theirs).mean()),
        "official_visible_recall": float((~ours & ~theirs).sum() / max((~theirs).sum(), 1)),
        "invalid": float(target.invalid.mean()),
        "official_invalid": float(official["invalid"].mean()),
        "sweep_extra": int((sweep & ~binary).sum()),
        "sweep_missing": int((~sweep & binary).sum()),
    }
