"""The statistics of the held-out synthetic check (``gssc heldout``) and its record in the model cards.

- :func:`paired_bootstrap`: the 95 % percentile interval of an mIoU difference between two models
  scored on the same scenes, resampling scenes with replacement and pooling each resample's confusion
  matrices as the official evaluator pools frames.
- :func:`card_metrics`: the ``metrics`` of the base's and the refiner's model cards from a result.
- :func:`update_cards`: write those ``metrics`` into the two cards (their ``files`` sha256 untouched,
  so the checkpoints still verify).

Scores in a result are percent (``SSCScores.to_dict``); confusion matrices are int64 ``[20, 20]``
(rows prediction, columns ground truth).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from models.metrics import SSCScores

# the per-variant scores a model card records
CARD_METRIC_KEYS = ("miou", "completion_iou", "precision", "recall", "per_class", "vru_iou", "frames")


def paired_bootstrap(base: np.ndarray, refined: np.ndarray, resamples: int, seed: int) -> dict:
    """95 % percentile interval of mIoU(refined) − mIoU(base) over scenes resampled with replacement.

    ``base``, ``refined``: per-scene confusion matrices ``[S, 20, 20]`` int64 (same scenes, same order).
    Each resample sums the drawn scenes' matrices (the official global confusion) for both models.
    Returns ``delta_miou`` (the point estimate on every scene) and ``ci95`` ``[lo, hi]`` in percentage
    points, ``resamples``, ``scenes`` (S) and ``excludes_zero`` (the interval lies on one side of 0)."""

    def miou(conf: np.ndarray) -> float:
        return SSCScores.from_confusion(conf).miou

    n = base.shape[0]
    rng = np.random.default_rng(seed)
    deltas = np.empty(resamples)
    for r in range(resamples):
        idx = rng.integers(0, n, size=n)
        deltas[r] = miou(refined[idx].sum(axis=0)) - miou(base[idx].sum(axis=0))
    point = miou(refined.sum(axis=0)) - miou(base.sum(axis=0))
    lo, hi = np.percentile(deltas, [2.5, 97.5])
    return {
        "delta_miou": point * 100.0,
        "ci95": [lo * 100.0, hi * 100.0],
        "resamples": resamples,
        "scenes": n,
        "excludes_zero": bool(lo > 0 or hi < 0),
    }


def _metrics_of(scores: dict) -> dict:
    return {k: scores[k] for k in CARD_METRIC_KEYS}


def card_metrics(out: dict) -> tuple[dict, dict]:
    """The ``metrics`` of the base's card and of the refiner's card from a ``gssc heldout`` result ``out``
    (its ``base``, ``refined_n1``, optional ``refined_n4`` / ``refined_n1_d4`` scores in percent, its
    ``base_model``, ``bootstrap_refined_n1_minus_base`` and ``data``)."""
    data = out["data"]
    base = {**_metrics_of(out["base"]), "units": "percent", "data": data}
    refiner = {
        **_metrics_of(out["refined_n1"]),
        "units": "percent",
        "steps": 1,
        "tta": "none",
        "base": out["base_model"],
        "base_miou": out["base"]["miou"],
        "refined_n1_minus_base": out["bootstrap_refined_n1_minus_base"],
        "variants": {k: _metrics_of(out[k]) for k in ("refined_n4", "refined_n1_d4") if k in out},
        "data": data,
    }
    return base, refiner


def update_cards(out: dict, base_dir: Path, refiner_dir: Path) -> None:
    """Record the held-out scores of ``out`` in the ``metrics`` of the model cards (``config.json``) in
    ``base_dir`` and ``refiner_dir`` (the weights' sha256 in ``files`` are untouched, so the checkpoints
    still verify)."""
    from models.checkpoints import CARD_FILE, ModelCard

    base_metrics, refiner_metrics = card_metrics(out)
    base = ModelCard.read(base_dir)
    base.metrics = base_metrics
    (Path(base_dir) / CARD_FILE).write_text(json.dumps(base.to_dict(), indent=2) + "\n")
    refiner = ModelCard.read(refiner_dir)
    refiner.metrics = refiner_metrics
    (Path(refiner_dir) / CARD_FILE).write_text(json.dumps(refiner.to_dict(), indent=2) + "\n")
