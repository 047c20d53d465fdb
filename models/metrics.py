"""SSC scoring exactly as the official SemanticKITTI ``evaluate_completion.py`` (docs/method.md,
"Official scoring"), plus the project's extra metrics: VRU-IoU, SC-mIoU (configurable hazard tiers) and
DW-IoU (docs/method.md, "Metrics (DW-IoU)").

Official semantics, in short:

1. one lookup table over raw ids 0..358 maps every known raw id to its train id and every id that
   maps to 0 (outlier 1, other-structure 52, other-object 99, every unknown id) to 255, raw 0 to 0;
   the SAME table is applied to the ground truth and to the prediction;
2. a voxel is scored when ``target != 255`` and ``invalid != 1``: only the target decides;
3. one global 20 x 20 confusion matrix over all frames, rows = prediction, columns = ground truth;
4. ``IoU_c = TP / (TP + FP + FN + 1e-15)``, mIoU = mean over classes 1..19 (absent classes count 0);
5. completion (occupied = class >= 1): precision, recall (denominators + float32 eps) and
   ``IoU_completion = sum(conf[1:, 1:]) / (sum(conf) - conf[0, 0])``.

Where the official script would crash (a prediction or ground-truth id >= 359, or a scored prediction
voxel whose id maps to 255 — the usual symptom of writing train ids instead of raw ids), this module
raises a :class:`~models.semkitti.FormatError` that says so instead, naming the file and the ids.

Memory is bounded: each frame is reduced to a 20 x 20 ``int64`` count with one ``np.bincount``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from importlib import resources
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import yaml

from models.semkitti import (
    CLASS_NAMES,
    EVAL_LUT_SIZE,
    IGNORE_INDEX,
    LABEL_BYTES,
    NUM_CLASSES,
    RAW_TO_TRAIN,
    VRU_CLASSES,
    FormatError,
    Frame,
    MissingFilesError,
    list_frames,
    read_bits,
    read_labels,
)

logger = logging.getLogger(__name__)

#: The official script adds ``np.finfo(np.float32).eps`` to the precision and recall denominators.
OFFICIAL_EPSILON: float = float(np.finfo(np.float32).eps)
#: ... and ``1e-15`` to every IoU union (semantic-kitti-api ``iouEval.getIoU``).
IOU_UNION_EPSILON: float = 1e-15


def _as_numpy(x: Any, name: str, kinds: str = "ui") -> np.ndarray:
    """numpy arrays pass through; torch tensors (any device) are detached and copied to the host.
    ``kinds``: the accepted numpy dtype kinds (integer labels by default, ``"uib"`` for masks)."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        x = x.detach().cpu().numpy()
    arr = np.asarray(x)
    if arr.dtype.kind not in kinds:
        raise FormatError(f"{name}: expected integer {'labels' if kinds == 'ui' else 'mask'}, got dtype {arr.dtype}")
    return arr


def _describe_bad_prediction(values: np.ndarray, source: str) -> str:
    values = [int(v) for v in values[:12]]
    looks_like_train_ids = all(0 <= v < NUM_CLASSES for v in values)
    hint = (
        " These look like TRAIN ids (0..19): prediction files must hold uint16 RAW SemanticKITTI ids; "
        "convert with models.semkitti.train_to_raw()."
        if looks_like_train_ids
        else " Prediction files must hold uint16 raw ids of the 19 scored classes (or 0 = empty)."
    )
    return (
        f"{source}: scored voxels hold prediction ids {values} that are not raw ids of a scored class "
        f"(the official evaluator maps them to 255 and crashes).{hint}"
    )


class SSCConfusion:
    """Global confusion matrix over frames (rows = prediction, columns = ground truth, train ids).

    ``matrix`` is ``int64 [num_classes, num_classes]``; ``frames`` counts the ``add_*`` calls."""

    def __init__(self, num_classes: int = NUM_CLASSES):
        if num_classes < 2:
            raise ValueError(f"num_classes must be >= 2, got {num_classes}")
        self.num_classes = int(num_classes)
        self.matrix = np.zeros((self.num_classes, self.num_classes), dtype=np.int64)
        self.frames = 0

    # -- accumulation ---------------------------------------------------------------------------

    def _accumulate(self, pred: np.ndarray, target: np.ndarray) -> None:
        n = self.num_classes
        flat = pred.astype(np.int64, copy=False) * n + target.astype(np.int64, copy=False)
        self.matrix += np.bincount(flat, minlength=n * n).reshape(n, n)
        self.frames += 1

    def add_raw(
        self, pred_raw, target_raw, invalid=None, *, source: str = "prediction", target_source: str | None = None
    ) -> None:
        """Add one frame with the official semantics.

        ``pred_raw``, ``target_raw``: uint16 raw SemanticKITTI ids, same shape (any, e.g. ``[256,256,32]``
        or flat ``[2097152]``). ``invalid``: optional 0/1 or bool array of the same shape; voxels
        with ``invalid == 1`` are not scored. ``source`` names the frame (the prediction file) in error
        messages, ``target_source`` the ground truth (default: ``source``). Ids >= 359 in either are an
        error naming them (the official script crashes on them)."""
        if self.num_classes != NUM_CLASSES:
            raise ValueError("add_raw uses the SemanticKITTI label map and needs num_classes = 20")
        pred = _as_numpy(pred_raw, f"{source} (prediction)")
        target = _as_numpy(target_raw, f"{source} (target)")
        if pred.shape != target.shape:
            raise FormatError(f"{source}: prediction shape {pred.shape} differs from target shape {target.shape}")
        if pred.size and (int(pred.min()) < 0 or int(pred.max()) >= EVAL_LUT_SIZE):
            raise FormatError(
                f"{source}: prediction ids must lie in 0..{EVAL_LUT_SIZE - 1} (the official lookup table); "
                f"found {int(pred.min())}..{int(pred.max())}"
            )
        if target.size and (int(target.min()) < 0 or int(target.max()) >= EVAL_LUT_SIZE):
            ids = np.unique(target[(target < 0) | (target >= EVAL_LUT_SIZE)])
            shown = ", ".join(str(int(i)) for i in ids[:10]) + (f" and {len(ids) - 10} more" if len(ids) > 10 else "")
            raise FormatError(
                f"{target_source or source}: ground-truth raw ids must lie in 0..{EVAL_LUT_SIZE - 1} (the official "
                f"lookup table; evaluate_completion.py crashes on larger ids); found {shown}"
            )
        target_train = RAW_TO_TRAIN[target]
        mask = target_train != IGNORE_INDEX
        if invalid is not None:
            invalid = _as_numpy(invalid, f"{source} (invalid)", kinds="uib")
            if invalid.shape != target.shape:
                raise FormatError(
                    f"{source}: invalid mask shape {invalid.shape} differs from target shape {target.shape}"
                )
            mask &= invalid != 1
        pred_scored = pred[mask]
        pred_train = RAW_TO_TRAIN[pred_scored]
        bad = pred_train == IGNORE_INDEX
        if bad.any():
            raise FormatError(_describe_bad_prediction(np.unique(pred_scored[bad]), source))
        self._accumulate(pred_train, target_train[mask])

    def add_train(self, pred, target, mask=None, *, source: str = "prediction") -> None:
        """Add one frame in train ids: ``pred`` uint8 0..19, ``target`` uint8 0..19 or 255 (ignored),
        ``mask`` optional bool (True = score this voxel), all the same shape. Torch tensors accepted."""
        pred = _as_numpy(pred, f"{source} (prediction)")
        target = _as_numpy(target, f"{source} (target)")
        if pred.shape != target.shape:
            raise FormatError(f"{source}: prediction shape {pred.shape} differs from target shape {target.shape}")
        valid = target != IGNORE_INDEX
        if mask is not None:
            mask = _as_numpy(mask, f"{source} (mask)", kinds="uib")
            if mask.shape != target.shape:
                raise FormatError(f"{source}: mask shape {mask.shape} differs from target shape {target.shape}")
            valid &= mask.astype(bool)
        p, t = pred[valid], target[valid]
        n = self.num_classes
        if t.size and (int(t.min()) < 0 or int(t.max()) >= n):
            raise FormatError(
                f"{source}: target train ids must lie in 0..{n - 1} or be {IGNORE_INDEX}; found {int(t.max())}"
            )
        if p.size and (int(p.min()) < 0 or int(p.max()) >= n):
            bad = np.unique(p[(p < 0) | (p >= n)])[:10].tolist()
            raise FormatError(f"{source}: prediction train ids must lie in 0..{n - 1} on scored voxels; found {bad}")
        self._accumulate(p, t)

    def merge(self, other: "SSCConfusion") -> "SSCConfusion":
        """Add another accumulator's counts (e.g. from a worker process) into this one; returns self."""
        if not isinstance(other, SSCConfusion) or other.num_classes != self.num_classes:
            raise ValueError("can only merge an SSCConfusion with the same number of classes")
        self.matrix += other.matrix
        self.frames += other.frames
        return self

    def reset(self) -> None:
        self.matrix[:] = 0
        self.frames = 0

    # -- scores ---------------------------------------------------------------------------------

    def compute(self, sc_tiers: "Sequence[SCTier] | None" = None) -> "SSCScores":
        """Scores of everything added so far (see :class:`SSCScores`)."""
        return SSCScores.from_confusion(self.matrix, frames=self.frames, sc_tiers=sc_tiers)


def _nan_to_none(x: float) -> float | None:
    return None if x is None or math.isnan(x) else x


@dataclasses.dataclass(frozen=True)
class SSCScores:
    """Scores from a confusion matrix. Every score is a FRACTION in [0, 1] (``nan`` where the
    official formula divides 0 by 0, i.e. nothing occupied was scored); ``to_dict`` gives percent."""

    confusion: np.ndarray  # int64 [C, C], rows prediction, columns ground truth
    per_class_iou: np.ndarray  # float64 [C]; index 0 = empty (not in the mean)
    miou: float
    completion_iou: float
    precision: float
    recall: float
    vru_iou: float
    sc_miou: float
    frames: int
    class_names: tuple[str, ...] = CLASS_NAMES

    @classmethod
    def from_confusion(
        cls, confusion: np.ndarray, *, frames: int = 0, sc_tiers: "Sequence[SCTier] | None" = None
    ) -> "SSCScores":
        conf = np.asarray(confusion, dtype=np.int64)
        if conf.ndim != 2 or conf.shape[0] != conf.shape[1]:
            raise ValueError(f"confusion must be square, got shape {conf.shape}")
        tp = np.diag(conf).astype(np.float64)
        fp = conf.sum(axis=1) - tp
        fn = conf.sum(axis=0) - tp
        iou = tp / (tp + fp + fn + IOU_UNION_EPSILON)
        occupied_hit = float(conf[1:, 1:].sum())
        precision = occupied_hit / (float(conf[1:, :].sum()) + OFFICIAL_EPSILON)
        recall = occupied_hit / (float(conf[:, 1:].sum()) + OFFICIAL_EPSILON)
        union = float(conf.sum() - conf[0, 0])
        if union == 0:
            logger.warning("no occupied voxel was predicted or present among the scored voxels: completion IoU is nan")
            completion = float("nan")
        else:
            completion = occupied_hit / union
        full = conf.shape[0] == NUM_CLASSES
        return cls(
            confusion=conf.copy(),
            per_class_iou=iou,
            miou=float(iou[1:].mean()),
            completion_iou=completion,
            precision=precision,
            recall=recall,
            vru_iou=float(iou[list(VRU_CLASSES)].mean()) if full else float("nan"),
            sc_miou=sc_miou(iou, DEFAULT_SC_TIERS if sc_tiers is None else sc_tiers) if full else float("nan"),
            frames=int(frames),
            class_names=CLASS_NAMES if full else tuple(f"class_{i}" for i in range(conf.shape[0])),
        )

    def to_dict(self) -> dict[str, Any]:
        """The ``gssc eval --json`` schema: every score in PERCENT (``None`` for nan)."""
        pct = lambda v: _nan_to_none(float(v) * 100.0)  # noqa: E731
        return {
            "miou": pct(self.miou),
            "completion_iou": pct(self.completion_iou),
            "precision": pct(self.precision),
            "recall": pct(self.recall),
            "per_class": {self.class_names[i]: pct(self.per_class_iou[i]) for i in range(1, len(self.class_names))},
            "vru_iou": pct(self.vru_iou),
            "sc_miou": pct(self.sc_miou),
            "frames": self.frames,
        }

    def official_lines(self) -> list[str]:
        """The result lines ``evaluate_completion.py`` prints, character for character (its
        ``str(np.round(x * 100, 2))`` formatting included, and its tab separators)."""
        lines = ["Validation set:", f"IoU avg {self.miou:.3f}"]
        lines += [
            f"IoU class {i} [{self.class_names[i]}] = {self.per_class_iou[i]:.3f}"
            for i in range(1, len(self.class_names))
        ]
        r = lambda v: str(np.round(np.float64(v) * 100, 2))  # noqa: E731
        lines += [
            f"Precision =\t{r(self.precision)}",
            f"Recall =\t{r(self.recall)}",
            f"IoU Cmpltn =\t{r(self.completion_iou)}",
            f"mIoU SSC =\t{r(self.miou)}",
        ]
        return lines

    def official_scores(self) -> dict[str, float]:
        """The content of the official ``scores.txt`` (fractions): ``iou_completion``, ``iou_mean``,
        ``iou_<classname>`` for classes 1..19."""
        out = {"iou_completion": float(self.completion_iou), "iou_mean": float(self.miou)}
        out.update(
            {f"iou_{self.class_names[i]}": float(self.per_class_iou[i]) for i in range(1, len(self.class_names))}
        )
        return out

    def write_scores_txt(self, directory: str | Path) -> Path:
        """Write ``<directory>/scores.txt`` as the official script does (YAML, block style)."""
        path = Path(directory) / "scores.txt"
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w") as fh:
            yaml.safe_dump(self.official_scores(), fh, default_flow_style=False)
        return path


# ---------------------------------------------------------------------------------------------
# SC-mIoU


@dataclasses.dataclass(frozen=True)
class SCTier:
    """One hazard tier: a name, a non-negative weight and the train ids (1..19) it holds."""

    name: str
    weight: float
    classes: tuple[int, ...]


def parse_sc_tiers(spec: Mapping[str, Any], *, source: str = "SC tiers") -> tuple[SCTier, ...]:
    """Validate ``{"tiers": [{"name", "weight", "classes": [names or train ids]}, ...]}``.

    Every class 1..19 must appear in exactly one tier; weights are >= 0 with a positive total."""
    if not isinstance(spec, Mapping) or not isinstance(spec.get("tiers"), list) or not spec["tiers"]:
        raise ValueError(f"{source}: expected a mapping with a non-empty 'tiers' list")
    by_name = {n: i for i, n in enumerate(CLASS_NAMES)}
    tiers: list[SCTier] = []
    seen: dict[int, str] = {}
    for k, entry in enumerate(spec["tiers"]):
        if not isinstance(entry, Mapping) or not {"name", "weight", "classes"} <= set(entry):
            raise ValueError(f"{source}: tier {k} needs 'name', 'weight' and 'classes'")
        name = str(entry["name"])
        try:
            weight = float(entry["weight"])
        except (TypeError, ValueError):
            raise ValueError(f"{source}: tier {name!r} has a non-numeric weight {entry['weight']!r}") from None
        if not math.isfinite(weight) or weight < 0:
            raise ValueError(f"{source}: tier {name!r} weight must be finite and >= 0, got {weight}")
        ids: list[int] = []
        for c in entry["classes"]:
            cid = by_name.get(c) if isinstance(c, str) else (int(c) if isinstance(c, int) else None)
            if cid is None or not 1 <= cid < NUM_CLASSES:
                raise ValueError(
                    f"{source}: tier {name!r}: unknown class {c!r} (use names of classes 1..19: "
                    f"{', '.join(CLASS_NAMES[1:])})"
                )
            if cid in seen:
                raise ValueError(f"{source}: class {CLASS_NAMES[cid]!r} is in tiers {seen[cid]!r} and {name!r}")
            seen[cid] = name
            ids.append(cid)
        tiers.append(SCTier(name, weight, tuple(ids)))
    missing = [CLASS_NAMES[c] for c in range(1, NUM_CLASSES) if c not in seen]
    if missing:
        raise ValueError(f"{source}: classes {missing} are in no tier (every class 1..19 needs one)")
    if sum(t.weight * len(t.classes) for t in tiers) <= 0:
        raise ValueError(f"{source}: all weights are 0")
    return tuple(tiers)


def load_sc_tiers(path: str | Path | None = None) -> tuple[SCTier, ...]:
    """Load tiers from a YAML file, or the bundled default ``models/configs/sc_tiers.yaml``."""
    if path is None:
        text = resources.files("models").joinpath("configs/sc_tiers.yaml").read_text()
        source = "models/configs/sc_tiers.yaml"
    else:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: SC-mIoU tier file not found")
        text, source = path.read_text(), str(path)
    try:
        spec = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ValueError(f"{source}: not valid YAML: {err}") from None
    return parse_sc_tiers(spec, source=source)


#: The project's own default tiers (see models/configs/sc_tiers.yaml); NOT the paper's.
DEFAULT_SC_TIERS: tuple[SCTier, ...] = load_sc_tiers()


def sc_miou(per_class_iou, tiers: Sequence[SCTier] = DEFAULT_SC_TIERS) -> float:
    """Safety-critical mIoU: ``sum_c w_c IoU_c / sum_c w_c`` over classes 1..19.

    ``per_class_iou``: ``[20]`` (index 0 = empty, ignored) or ``[19]`` (classes 1..19), fractions."""
    iou = np.asarray(per_class_iou, dtype=np.float64).reshape(-1)
    if iou.size == NUM_CLASSES - 1:
        iou = np.concatenate([[0.0], iou])
    if iou.size != NUM_CLASSES:
        raise ValueError(f"per_class_iou must have 20 (or 19) entries, got {iou.size}")
    weights = np.zeros(NUM_CLASSES)
    for tier in tiers:
        weights[list(tier.classes)] = tier.weight
    return float((weights * iou).sum() / weights.sum())


# ---------------------------------------------------------------------------------------------
# DW-IoU (docs/method.md, "Metrics (DW-IoU)")


def dw_iou(iou, rate_fps: float, window_s: float = 1.0):
    """Deployment-weighted IoU ``1 - (1 - IoU)^(R * T_w)``.

    ``iou``: a fraction or an array of fractions in [0, 1]; ``rate_fps`` R: the deployed END-TO-END
    frame rate (> 0); ``window_s`` T_w: the reaction window in seconds (> 0). An optimistic upper
    bound (frames are correlated), not a detection probability. Returns float or float64 array."""
    arr = np.asarray(iou, dtype=np.float64)
    if np.any(~np.isfinite(arr)) or np.any(arr < 0) or np.any(arr > 1):
        raise ValueError(f"IoU must be a fraction in [0, 1], got {iou!r} (divide percentages by 100)")
    if not (math.isfinite(rate_fps) and rate_fps > 0):
        raise ValueError(f"rate_fps must be a positive frame rate, got {rate_fps!r}")
    if not (math.isfinite(window_s) and window_s > 0):
        raise ValueError(f"window_s must be a positive number of seconds, got {window_s!r}")
    out = 1.0 - (1.0 - arr) ** (float(rate_fps) * float(window_s))
    return float(out) if out.ndim == 0 else out


def dw_vru_iou(vru_ious: Iterable[float], rate_fps: float, window_s: float = 1.0) -> float:
    """DW-VRU-IoU: the MEAN of the per-class DW-IoU over person, bicyclist, motorcyclist (fractions),
    not the DW-IoU of the mean IoU."""
    vals = np.asarray(list(vru_ious), dtype=np.float64)
    if vals.shape != (len(VRU_CLASSES),):
        raise ValueError(f"need {len(VRU_CLASSES)} VRU IoUs (person, bicyclist, motorcyclist), got {vals.tolist()}")
    return float(np.mean(dw_iou(vals, rate_fps, window_s)))


# ---------------------------------------------------------------------------------------------
# Scoring a prediction folder


def check_predictions(frames: Sequence[Frame], predictions_root: str | Path) -> list[Path]:
    """The prediction file of every frame, after checking them ALL: every missing file is listed in
    one :class:`MissingFilesError`, every file of the wrong size in one :class:`FormatError`."""
    predictions_root = Path(predictions_root)
    paths = [f.prediction_path(predictions_root) for f in frames]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        err = MissingFilesError(missing, f"prediction files under {predictions_root}")
        typo = {p.parent.parent / "predicitons" for p in missing}
        if any(d.is_dir() for d in typo):
            err.args = (
                err.args[0] + "\n(found a misspelled 'predicitons/' folder, as LMSCNet's test script "
                "writes: rename it to 'predictions/')",
            )
        raise err
    wrong = [(p, p.stat().st_size) for p in paths if p.stat().st_size != LABEL_BYTES]
    if wrong:
        shown = "\n  ".join(f"{p}: {n} bytes" for p, n in wrong[:50])
        raise FormatError(
            f"{len(wrong)} prediction files do not hold {LABEL_BYTES} bytes (256 x 256 x 32 uint16 raw ids):\n  {shown}"
        )
    return paths


def evaluate_predictions(
    dataset_root: str | Path,
    predictions_root: str | Path | None = None,
    *,
    split: str = "valid",
    sequences: Sequence[str] | None = None,
    sc_tiers: Sequence[SCTier] | None = None,
    progress: bool = True,
) -> SSCScores:
    """Score ``<predictions_root>/sequences/XX/predictions/NNNNNN.label`` against the ground truth
    ``<dataset_root>/sequences/XX/voxels/NNNNNN.{label,invalid}`` exactly as the official script.

    Frames are those with a ground-truth ``.label`` in the split (or ``sequences``). All inputs are
    checked before any scoring; memory stays at a few frames (one 20 x 20 matrix is accumulated)."""
    from tqdm import tqdm

    predictions_root = Path(dataset_root if predictions_root is None else predictions_root)
    frames = list_frames(dataset_root, split, sequences, require=("label", "invalid"), discover="label")
    if not frames:
        where = f"sequences {list(sequences)}" if sequences is not None else f"the {split!r} split"
        raise FileNotFoundError(
            f"{dataset_root}: no ground-truth voxel labels (sequences/XX/voxels/NNNNNN.label) for {where}: "
            "nothing to score (the test split has no public labels: score it on the leaderboard)"
        )
    paths = check_predictions(frames, predictions_root)
    conf = SSCConfusion()
    for frame, pred_path in tqdm(list(zip(frames, paths)), desc="scoring", unit="frame", disable=not progress):
        target = read_labels(frame.label_path)
        invalid = read_bits(frame.invalid_path)
        pred = read_labels(pred_path)
        conf.add_raw(pred, target, invalid, source=str(pred_path), target_source=str(frame.label_path))
    logger.info("scored %d frames from %s", conf.frames, predictions_root)
    return conf.compute(sc_tiers)


__all__ = [
    "DEFAULT_SC_TIERS",
    "IOU_UNION_EPSILON",
    "OFFICIAL_EPSILON",
    "SCTier",
    "SSCConfusion",
    "SSCScores",
    "check_predictions",
    "evaluate_predictions",
    "dw_iou",
    "dw_vru_iou",
    "load_sc_tiers",
    "parse_sc_tiers",
    "sc_miou",
]
