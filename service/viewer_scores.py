"""The scores the viewer shows beside its panels (``POST /viewer/score``), computed with the project's
own evaluators so the page never holds a second copy of a formula:

- voxel level: :class:`models.metrics.SSCConfusion` (the official semantics) on the voxels whose ground
  truth is a class or empty; the page sends the ground truth with every voxel it must not score (no
  class, or outside the sample's known region: its ``.invalid``) set to 255;
- point level, where the sample has labelled points (the real demo scene):
  :class:`models.point_eval.PointConfusion`, every labelled point taking its voxel's label (v1.1).

Scores are percent, as ``SSCScores.to_dict`` and ``PointConfusion.scores`` give them.
"""

from __future__ import annotations

import numpy as np

from models.metrics import SSCConfusion
from models.point_eval import PointConfusion

SCORE_PARTS = ("base", "refined", "ground_truth")
VOXEL_KEYS = ("miou", "completion_iou", "precision", "recall")
POINT_CONVENTION = "v1.1"  # the demo sweeps' convention (service.demo_real.Z_CONVENTION)


def split_parts(body: bytes, names: list[str], grid: tuple[int, int, int]) -> dict[str, np.ndarray]:
    """``body``: one uint8 train-id grid per name, in order -> ``{name: uint8 [X, Y, Z]}``.
    Raises ValueError naming what is wrong."""
    unknown = [n for n in names if n not in SCORE_PARTS]
    if unknown or not names or len(set(names)) != len(names):
        raise ValueError(f"parts must name each of {', '.join(SCORE_PARTS)} at most once; got {','.join(names)}")
    n = int(np.prod(grid))
    if len(body) != n * len(names):
        raise ValueError(
            f"the body must hold {len(names)} uint8 grids of {'x'.join(map(str, grid))} ({n * len(names):,} bytes), "
            f"got {len(body):,} bytes"
        )
    flat = np.frombuffer(body, dtype=np.uint8)
    return {name: flat[i * n : (i + 1) * n].reshape(grid) for i, name in enumerate(names)}


def voxel_scores(predictions: dict[str, np.ndarray], truth: np.ndarray) -> dict:
    """Official scores of each prediction against ``truth`` (255 = not scored)."""
    out = {"scored_voxels": int((truth != 255).sum()), "layers": {}}
    for name, pred in predictions.items():
        confusion = SSCConfusion()
        confusion.add_train(pred, truth, source=f"the {name} prediction")
        scores = confusion.compute().to_dict()
        out["layers"][name] = {k: scores[k] for k in VOXEL_KEYS}
    return out


def point_scores(predictions: dict[str, np.ndarray], points: np.ndarray, semantic: np.ndarray) -> dict:
    """Point-level scores of each prediction at the labelled points ``points`` ``[N, >=3]``."""
    out = {"points": 0, "layers": {}}
    for name, pred in predictions.items():
        confusion = PointConfusion()
        confusion.add(pred, points, semantic, POINT_CONVENTION)
        scores = confusion.scores()
        out["points"] = scores["points_scored"]
        out["layers"][name] = {"miou": scores["miou"], "accuracy": scores["accuracy"]}
    return out
