"""SemanticKITTI formats: packed-bit grids, uint16 voxel labels, velodyne scans, point labels,
the label maps of the dataset (docs/method.md, "Label map"), colours, the official splits and a dataset walker.

Grids are numpy arrays indexed ``[x, y, z]`` with shape ``GRID_SHAPE`` (C order, z fastest).
Packed-bit files store one bit per voxel, most significant bit first (numpy's default bit order).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

GRID_SHAPE: tuple[int, int, int] = (256, 256, 32)
NUM_VOXELS: int = GRID_SHAPE[0] * GRID_SHAPE[1] * GRID_SHAPE[2]  # 2,097,152
PACKED_BYTES: int = NUM_VOXELS // 8  # 262,144
LABEL_BYTES: int = NUM_VOXELS * 2  # 4,194,304
NUM_CLASSES: int = 20
IGNORE_INDEX: int = 255
VOXEL_SIZE_M: float = 0.2
GRID_MIN_M: tuple[float, float, float] = (0.0, -25.6, -2.0)
SENSOR_VOXEL: tuple[float, float, float] = (0.0, 128.0, 10.0)

CLASS_NAMES: tuple[str, ...] = (
    "empty",
    "car",
    "bicycle",
    "motorcycle",
    "truck",
    "other-vehicle",
    "person",
    "bicyclist",
    "motorcyclist",
    "road",
    "parking",
    "sidewalk",
    "other-ground",
    "building",
    "fence",
    "vegetation",
    "trunk",
    "terrain",
    "pole",
    "traffic-sign",
)
VRU_CLASSES: tuple[int, ...] = (6, 7, 8)
# Voxel counts per train id over the SemanticKITTI training set (docs/method.md, "Label map"): the class
# weights of LMSCNet's loss and the prior of the PS³ scene filters.
CLASS_VOXEL_COUNTS: np.ndarray = np.array(
    [
        5.41773033e9,
        1.57835390e7,
        1.25136e5,
        1.18809e5,
        6.46799e5,
        8.21951e5,
        2.62978e5,
        2.83696e5,
        2.0475e5,
        6.16887030e7,
        4.502961e6,
        4.4883650e7,
        2.269923e6,
        5.6840218e7,
        1.5719652e7,
        1.58442623e8,
        2.061623e6,
        3.6970522e7,
        1.151988e6,
        3.34146e5,
    ],
    dtype=np.float64,
)

# raw id -> (name, train id or None for "ignore", BGR colour), as in semantic-kitti.yaml (docs/method.md, "Label map").
RAW_CLASSES: dict[int, tuple[str, int | None, tuple[int, int, int]]] = {
    0: ("unlabeled", 0, (0, 0, 0)),
    1: ("outlier", None, (0, 0, 255)),
    10: ("car", 1, (245, 150, 100)),
    11: ("bicycle", 2, (245, 230, 100)),
    13: ("bus", 5, (250, 80, 100)),
    15: ("motorcycle", 3, (150, 60, 30)),
    16: ("on-rails", 5, (255, 0, 0)),
    18: ("truck", 4, (180, 30, 80)),
    20: ("other-vehicle", 5, (255, 0, 0)),
    30: ("person", 6, (30, 30, 255)),
    31: ("bicyclist", 7, (200, 40, 255)),
    32: ("motorcyclist", 8, (90, 30, 150)),
    40: ("road", 9, (255, 0, 255)),
    44: ("parking", 10, (255, 150, 255)),
    48: ("sidewalk", 11, (75, 0, 75)),
    49: ("other-ground", 12, (75, 0, 175)),
    50: ("building", 13, (0, 200, 255)),
    51: ("fence", 14, (50, 120, 255)),
    52: ("other-structure", None, (0, 150, 255)),
    60: ("lane-marking", 9, (170, 255, 150)),
    70: ("vegetation", 15, (0, 175, 0)),
    71: ("trunk", 16, (0, 60, 135)),
    72: ("terrain", 17, (80, 240, 150)),
    80: ("pole", 18, (150, 240, 255)),
    81: ("traffic-sign", 19, (0, 0, 255)),
    99: ("other-object", None, (255, 255, 50)),
    252: ("moving-car", 1, (245, 150, 100)),
    253: ("moving-bicyclist", 7, (200, 40, 255)),
    254: ("moving-person", 6, (30, 30, 255)),
    255: ("moving-motorcyclist", 8, (90, 30, 150)),
    256: ("moving-on-rails", 5, (255, 0, 0)),
    257: ("moving-bus", 5, (250, 80, 100)),
    258: ("moving-truck", 4, (180, 30, 80)),
    259: ("moving-other-vehicle", 5, (255, 0, 0)),
}

# train id -> raw id (the inverse map used to write predictions).
TRAIN_TO_RAW: np.ndarray = np.array(
    [0, 10, 11, 15, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 70, 71, 72, 80, 81], dtype=np.uint16
)

# Colours per train id, taken from the raw id each train id maps back to.
COLORS_BGR: np.ndarray = np.array([RAW_CLASSES[int(r)][2] for r in TRAIN_TO_RAW], dtype=np.uint8)
COLORS_RGB: np.ndarray = COLORS_BGR[:, ::-1].copy()

# The evaluator's lookup table has max key 259 + 100 = 359 entries, i.e. raw ids 0..358
# (evaluate_completion.py); a larger id makes the official script fail with an index error.
EVAL_LUT_SIZE: int = 359


def _build_eval_lut(size: int) -> np.ndarray:
    """raw -> train with the official evaluator's rule: every id that maps to 0 except raw 0 itself
    (outlier, other-structure, other-object, every unknown id) becomes 255."""
    lut = np.full(size, IGNORE_INDEX, dtype=np.uint8)
    for raw, (_, train, _) in RAW_CLASSES.items():
        if raw < size and train is not None:
            lut[raw] = train
    lut[0] = 0
    return lut


# A full uint16 table so any uint16 value can be looked up without bounds checks.
RAW_TO_TRAIN: np.ndarray = _build_eval_lut(65536)
KNOWN_RAW_IDS: frozenset[int] = frozenset(RAW_CLASSES)

SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10"),
    "valid": ("08",),
    "test": tuple(f"{i:02d}" for i in range(11, 22)),
}


class FormatError(ValueError):
    """A file does not have the size, dtype or content its format requires."""


# ---------------------------------------------------------------------------------------------
# Packed-bit grids (.bin, .invalid, .occluded)


def unpack_bits(data: bytes | np.ndarray, *, source: str = "buffer") -> np.ndarray:
    """262,144 packed bytes -> bool grid ``[256, 256, 32]`` (MSB first)."""
    arr = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) else np.asarray(data)
    if arr.dtype != np.uint8 or arr.size != PACKED_BYTES:
        raise FormatError(
            f"{source}: expected {PACKED_BYTES} packed bytes (uint8) for a {GRID_SHAPE} bit grid, "
            f"got {arr.size} elements of {arr.dtype}"
        )
    return np.unpackbits(arr.reshape(-1)).reshape(GRID_SHAPE).astype(bool)


def pack_bits(grid: np.ndarray) -> bytes:
    """bool (or 0/1) grid ``[256, 256, 32]`` -> 262,144 packed bytes (MSB first)."""
    grid = np.asarray(grid)
    if grid.shape != GRID_SHAPE:
        raise FormatError(f"expected a grid of shape {GRID_SHAPE}, got {grid.shape}")
    return np.packbits(grid.reshape(-1).astype(bool)).tobytes()


def _read_exact(path: str | os.PathLike, expected_bytes: int, what: str) -> bytes:
    path = Path(path)
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: missing {what} file") from None
    if size != expected_bytes:
        kind = "truncated" if size < expected_bytes else "oversized"
        raise FormatError(f"{path}: {kind} {what} file: expected {expected_bytes} bytes, found {size}")
    return path.read_bytes()


def read_bits(path: str | os.PathLike) -> np.ndarray:
    """Read a ``.bin`` / ``.invalid`` / ``.occluded`` voxel file -> bool ``[256, 256, 32]``."""
    return unpack_bits(_read_exact(path, PACKED_BYTES, "packed-bit voxel"), source=str(path))


def write_bits(path: str | os.PathLike, grid: np.ndarray) -> None:
    Path(path).write_bytes(pack_bits(grid))


# ---------------------------------------------------------------------------------------------
# uint16 voxel labels


def decode_labels(data: bytes | np.ndarray, *, source: str = "buffer", strict: bool = False) -> np.ndarray:
    """4,194,304 bytes (or a uint16 array of 2,097,152 values) -> uint16 raw-id grid ``[256, 256, 32]``.

    With ``strict=True`` raw ids that SemanticKITTI does not define raise :class:`FormatError`
    naming them (the evaluator itself treats them as ignored, so scoring never uses ``strict``)."""
    if isinstance(data, (bytes, bytearray, memoryview)):
        if len(data) != LABEL_BYTES:
            raise FormatError(f"{source}: expected {LABEL_BYTES} bytes of uint16 voxel labels, got {len(data)}")
        arr = np.frombuffer(data, dtype=np.uint16)
    else:
        arr = np.asarray(data)
        if arr.dtype != np.uint16:
            raise FormatError(f"{source}: voxel labels are uint16 raw ids, got dtype {arr.dtype}")
    if arr.size != NUM_VOXELS:
        raise FormatError(f"{source}: expected {NUM_VOXELS} uint16 voxel labels, got {arr.size}")
    if strict:
        check_raw_ids(arr, source=source)
    return arr.reshape(GRID_SHAPE)


def read_labels(path: str | os.PathLike, *, strict: bool = False) -> np.ndarray:
    """Read a voxel ``.label`` file (uint16 raw ids) -> uint16 ``[256, 256, 32]``.

    Wrong sizes raise :class:`FormatError` naming the file; ``strict=True`` also rejects unknown raw ids."""
    data = _read_exact(path, LABEL_BYTES, "uint16 voxel label")
    return decode_labels(data, source=str(path), strict=strict).copy()


def check_raw_ids(raw: np.ndarray, *, source: str = "labels") -> None:
    """Raise :class:`FormatError` naming ``source`` and the ids if ``raw`` holds ids that are not
    SemanticKITTI raw ids (docs/method.md, "Label map")."""
    present = np.unique(np.asarray(raw))
    unknown = [int(v) for v in present if int(v) not in KNOWN_RAW_IDS]
    if unknown:
        raise FormatError(
            f"{source}: unknown raw SemanticKITTI ids {unknown[:10]}{' ...' if len(unknown) > 10 else ''} "
            f"(known: {sorted(KNOWN_RAW_IDS)})"
        )


def write_labels(path: str | os.PathLike, raw_labels: np.ndarray) -> None:
    """Write uint16 raw ids ``[256, 256, 32]``. Train-id (uint8) input is rejected: convert with
    :func:`train_to_raw` first, since the evaluator and the leaderboard read raw ids."""
    raw_labels = np.asarray(raw_labels)
    if raw_labels.shape != GRID_SHAPE:
        raise FormatError(f"expected labels of shape {GRID_SHAPE}, got {raw_labels.shape}")
    if raw_labels.dtype != np.uint16:
        raise FormatError(f"voxel label files hold uint16 raw ids, got {raw_labels.dtype}; use train_to_raw()")
    Path(path).write_bytes(np.ascontiguousarray(raw_labels).tobytes())


def raw_to_train(raw: np.ndarray, *, strict: bool = False, source: str = "labels") -> np.ndarray:
    """raw ids -> train ids (uint8) with the evaluator's rule (ignored / unknown ids -> 255).

    With ``strict=True`` an unknown raw id raises :class:`FormatError` naming it."""
    raw = np.asarray(raw)
    if raw.dtype.kind not in "ui":
        raise FormatError(f"{source}: raw ids must be integers, got {raw.dtype}")
    if raw.size and (raw.min() < 0 or raw.max() > 65535):
        raise FormatError(f"{source}: raw ids must lie in 0..65535, found {int(raw.min())}..{int(raw.max())}")
    if strict:
        check_raw_ids(raw, source=source)
    return RAW_TO_TRAIN[raw.astype(np.int64)]


def train_to_raw(train: np.ndarray) -> np.ndarray:
    """train ids 0..19 -> uint16 raw ids. Values outside 0..19 raise :class:`FormatError`."""
    train = np.asarray(train)
    if train.size and (train.min() < 0 or train.max() >= NUM_CLASSES):
        raise FormatError(f"train ids must lie in 0..{NUM_CLASSES - 1}, found {int(train.min())}..{int(train.max())}")
    return TRAIN_TO_RAW[train.astype(np.int64)]


# ---------------------------------------------------------------------------------------------
# Velodyne scans and point labels


def read_scan(path: str | os.PathLike) -> np.ndarray:
    """Read a velodyne ``.bin`` -> float32 ``[N, 4]`` (x, y, z, remission)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: missing velodyne scan")
    size = path.stat().st_size
    if size % 16:
        raise FormatError(
            f"{path}: velodyne scans hold float32 N x 4 (16 bytes a point); {size} bytes is not a multiple of 16"
        )
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


def decode_scan(data: bytes, *, source: str = "buffer") -> np.ndarray:
    if len(data) % 16:
        raise FormatError(
            f"{source}: a scan is float32 N x 4 (16 bytes a point); {len(data)} bytes is not a multiple of 16"
        )
    return np.frombuffer(data, dtype=np.float32).reshape(-1, 4)


def read_point_labels(path: str | os.PathLike, num_points: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read a point ``.label`` (uint32) -> (semantic uint16 ``[N]``, instance uint16 ``[N]``)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: missing point label file")
    size = path.stat().st_size
    if size % 4:
        raise FormatError(f"{path}: point labels are uint32; {size} bytes is not a multiple of 4")
    if num_points is not None and size != 4 * num_points:
        raise FormatError(f"{path}: expected {num_points} point labels ({4 * num_points} bytes), found {size} bytes")
    raw = np.fromfile(path, dtype=np.uint32)
    return (raw & 0xFFFF).astype(np.uint16), (raw >> 16).astype(np.uint16)


# ---------------------------------------------------------------------------------------------
# Dataset walking


@dataclasses.dataclass(frozen=True)
class Frame:
    """One voxel frame of a SemanticKITTI root. Paths may not exist (see :func:`iter_frames`)."""

    root: Path
    sequence: str
    frame_id: str

    @property
    def voxel_dir(self) -> Path:
        return self.root / "sequences" / self.sequence / "voxels"

    @property
    def occupancy_path(self) -> Path:
        return self.voxel_dir / f"{self.frame_id}.bin"

    @property
    def label_path(self) -> Path:
        return self.voxel_dir / f"{self.frame_id}.label"

    @property
    def invalid_path(self) -> Path:
        return self.voxel_dir / f"{self.frame_id}.invalid"

    @property
    def occluded_path(self) -> Path:
        return self.voxel_dir / f"{self.frame_id}.occluded"

    @property
    def scan_path(self) -> Path:
        return self.root / "sequences" / self.sequence / "velodyne" / f"{self.frame_id}.bin"

    @property
    def point_label_path(self) -> Path:
        return self.root / "sequences" / self.sequence / "labels" / f"{self.frame_id}.label"

    def prediction_path(self, predictions_root: str | os.PathLike) -> Path:
        return Path(predictions_root) / "sequences" / self.sequence / "predictions" / f"{self.frame_id}.label"

    @property
    def key(self) -> str:
        return f"{self.sequence}/{self.frame_id}"


class MissingFilesError(FileNotFoundError):
    """Raised with the complete list of missing files, before any work starts."""

    def __init__(self, missing: Sequence[Path], what: str = "files"):
        self.missing = list(missing)
        shown = "\n  ".join(str(p) for p in self.missing[:50])
        more = f"\n  ... and {len(self.missing) - 50} more" if len(self.missing) > 50 else ""
        super().__init__(f"{len(self.missing)} missing {what}:\n  {shown}{more}")


_FRAME_FILES: dict[str, tuple[str, str]] = {
    # kind -> (Frame attribute, file suffix inside voxels/ used to discover frames)
    "occupancy": ("occupancy_path", ".bin"),
    "label": ("label_path", ".label"),
    "invalid": ("invalid_path", ".invalid"),
    "occluded": ("occluded_path", ".occluded"),
    "scan": ("scan_path", ""),
    "point_label": ("point_label_path", ""),
}


def iter_frames(
    root: str | os.PathLike,
    split: str = "valid",
    sequences: Sequence[str] | None = None,
    require: Sequence[str] = ("occupancy",),
    *,
    discover: str = "occupancy",
) -> Iterator[Frame]:
    """Yield the voxel frames of ``split`` (or of the given ``sequences``) under ``root``.

    Same arguments and checks as :func:`list_frames`; every check runs before the first frame
    is yielded."""
    yield from list_frames(root, split, sequences, require, discover=discover)


def list_frames(
    root: str | os.PathLike,
    split: str = "valid",
    sequences: Sequence[str] | None = None,
    require: Sequence[str] = ("occupancy",),
    *,
    discover: str = "occupancy",
) -> list[Frame]:
    """The voxel frames of ``split`` (or of ``sequences``, which overrides it) under ``root``, sorted
    by sequence then frame id.

    Frames are discovered from the ``voxels/*`` files of kind ``discover`` (``"occupancy"`` =
    ``*.bin``, the only kind the test split has; ``"label"`` = ``*.label``, as the official evaluator
    does). ``require`` names the file kinds (``occupancy``, ``label``, ``invalid``, ``occluded``,
    ``scan``, ``point_label``) every frame must have: all missing files are listed in ONE
    :class:`MissingFilesError`. Missing sequence directories raise a :class:`MissingFilesError` too."""
    root = Path(root)
    if sequences is None:
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; known: {sorted(SPLITS)}")
        sequences = SPLITS[split]
    for name in (*require, discover):
        if name not in _FRAME_FILES:
            raise ValueError(f"unknown frame file kind {name!r}; known: {sorted(_FRAME_FILES)}")
    suffix = _FRAME_FILES[discover][1]
    if not suffix:
        raise ValueError(f"frames are discovered from voxels/ files; {discover!r} does not live there")
    seqs = []
    for s in sequences:
        try:
            seqs.append(f"{int(s):02d}")
        except ValueError:
            raise ValueError(f"sequence names are numbers like '08', got {s!r}") from None
    missing_dirs = [root / "sequences" / s / "voxels" for s in seqs if not (root / "sequences" / s / "voxels").is_dir()]
    if missing_dirs:
        raise MissingFilesError(missing_dirs, f"sequence voxel directories under {root}")
    frames: list[Frame] = []
    for seq in seqs:
        vdir = root / "sequences" / seq / "voxels"
        ids = sorted(p.name[: -len(suffix)] for p in vdir.glob(f"*{suffix}"))
        frames.extend(Frame(root, seq, i) for i in ids)
    missing = [
        getattr(f, _FRAME_FILES[n][0]) for f in frames for n in require if not getattr(f, _FRAME_FILES[n][0]).exists()
    ]
    if missing:
        raise MissingFilesError(missing)
    return frames
