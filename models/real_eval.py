"""Scores on the real SemanticKITTI sample (``gssc realscans --split``), two levels:

- **point level** on every labelled scan of the split, each scan fed its own input sweep
  (:func:`models.realdata.input_sweep`, v1.1): every labelled point takes its voxel's predicted label
  (:mod:`models.point_eval`); it scores the observed surface only;
- **voxel level** (the official semantics, :class:`models.metrics.SSCConfusion`) on the accumulated
  targets of frames 000000 / 000005 (:meth:`models.realdata.RealSequence.build_target`: the frame's scan
  and the following ones), within their known region only. This is where completion counts.

Variants: the base, the refiner at N = 1, at N = 1 with D₄ TTA, the refiner on an all-empty base (the
ablation), and the trivial rules (all road; the height bands: the sweep copied with one class per z layer,
whose completion equals copying the sweep). Intervals: percentile bootstrap over scans (point level) and
over target frames (voxel level), the same resamples for every variant so that differences are paired. The
scans of a sequence are one second of one street: each result names how many sequences stand behind it.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from models.metrics import SSCConfusion, SSCScores
from models.point_eval import PointConfusion
from models.realdata import SAMPLE_ROOT, SPLITS, TARGET_FRAMES, open_sequences
from models.semkitti import CLASS_NAMES, NUM_CLASSES

log = logging.getLogger(__name__)

VARIANTS = (
    "base",
    "refined_n1",
    "refined_n1_d4",
    "refined_n1_empty_base",
    "trivial_height_bands",
    "trivial_all_road",
)
VERSION = "v1.1"  # the models' grid convention


def point_scores(matrix: np.ndarray) -> dict:
    """Point-level scores of a summed confusion (``PointConfusion`` semantics)."""
    pc = PointConfusion()
    pc.matrix = np.asarray(matrix, dtype=np.int64)
    out = pc.scores()
    for k in ("scans", "points_scored", "points_ignored", "points_outside"):
        out.pop(k)
    return out


def voxel_scores(matrix: np.ndarray) -> dict:
    return SSCScores.from_confusion(np.asarray(matrix, dtype=np.int64)).to_dict()


def bootstrap(
    matrices: dict[str, np.ndarray],
    score: Callable[[np.ndarray], dict],
    keys: Sequence[str],
    *,
    pairs: Sequence[tuple[str, str]] = (),
    resamples: int = 2000,
    seed: int = 0,
) -> dict:
    """Percentile 95 % intervals of ``score(sum of the resampled units' matrices)[key]`` per variant, and of
    the paired differences ``a - b`` for each pair. ``matrices[v]``: ``[units, C, C]``; one resample of the
    units serves every variant."""
    n = next(iter(matrices.values())).shape[0]
    rng = np.random.default_rng(seed)
    draws = {(v, k): [] for v in matrices for k in keys}
    diffs = {(a, b, k): [] for a, b in pairs for k in keys}
    for _ in range(resamples):
        idx = rng.integers(0, n, n)
        scored = {v: score(m[idx].sum(axis=0)) for v, m in matrices.items()}
        for v in matrices:
            for k in keys:
                draws[(v, k)].append(scored[v][k])
        for a, b in pairs:
            for k in keys:
                diffs[(a, b, k)].append(scored[a][k] - scored[b][k])
    ci = lambda xs: [float(np.percentile(xs, 2.5)), float(np.percentile(xs, 97.5))]  # noqa: E731
    return {
        "resamples": resamples,
        "units": n,
        "intervals": {v: {k: ci(draws[(v, k)]) for k in keys} for v in matrices},
        "paired": {f"{a} - {b}": {k: ci(diffs[(a, b, k)]) for k in keys} for a, b in pairs},
    }


@dataclasses.dataclass
class Predictor:
    """What is scored: ``base(occupancy) -> labels`` and a refinement pipeline (or None: base and trivial
    rules only)."""

    base: Callable[[np.ndarray], np.ndarray]
    pipeline: object | None
    bands: object | None
    variants: tuple[str, ...] = VARIANTS

    def predict(self, occupancy: np.ndarray) -> dict[str, np.ndarray]:
        from models.baselines import ablation_prediction, trivial_predictions

        out = {}
        want = set(self.variants)
        base = self.base(occupancy) if want & {"base", "refined_n1", "refined_n1_d4"} else None
        if "base" in want:
            out["base"] = base
        if self.pipeline is not None:
            if "refined_n1" in want:
                out["refined_n1"] = self.pipeline(occupancy=occupancy, base_labels=base, steps=1, tta="none").labels
            if "refined_n1_d4" in want:
                out["refined_n1_d4"] = self.pipeline(occupancy=occupancy, base_labels=base, steps=1, tta="d4").labels
            if "refined_n1_empty_base" in want:
                out["refined_n1_empty_base"] = ablation_prediction(self.pipeline, occupancy)
        out.update({k: v for k, v in trivial_predictions(occupancy, self.bands).items() if k in want})
        return out


def evaluate_split(
    split: str | Sequence[str],
    predictor: Predictor,
    *,
    root: str | Path = SAMPLE_ROOT,
    target_frames: Sequence[str] = TARGET_FRAMES,
    resamples: int = 2000,
    progress: bool = True,
) -> dict:
    """Both levels over a split (a name of :data:`models.realdata.SPLITS` or sequence names)."""
    from tqdm import tqdm

    sequences = open_sequences(split, root)
    jobs = [(s, fid) for s in sequences for fid in s.scan_ids]
    if not jobs:
        raise ValueError(f"no labelled scans in split {split!r} under {root}")
    variants = [v for v in predictor.variants]
    point_m = {v: [] for v in variants}
    voxel_m = {v: [] for v in variants}
    scan_keys, frame_keys, frame_info = [], [], []
    for seq, fid in tqdm(jobs, desc="real scans", unit="scan", disable=not progress):
        points, semantic = seq.scan(fid)
        occupancy = seq.input_sweep(fid, VERSION)
        preds = predictor.predict(occupancy)
        scan_keys.append(f"{seq.sequence}/{fid}")
        for v in variants:
            pc = PointConfusion()
            pc.add(preds[v], points, semantic, VERSION)
            point_m[v].append(pc.matrix)
        if fid in target_frames and seq.official(fid) is not None:
            target = seq.build_target(fid, version=VERSION)
            labels = target.scoring_labels()
            frame_keys.append(target.key)
            frame_info.append(
                {
                    "key": target.key,
                    "scans": list(target.scans),
                    "known_fraction": float(target.known.mean()),
                    "filled_voxels": target.filled,
                }
            )
            for v in variants:
                c = SSCConfusion()
                c.add_train(preds[v], labels, source=f"{target.key} {v}")
                voxel_m[v].append(c.matrix)
    point_m = {v: np.stack(m) for v, m in point_m.items()}
    pairs = [(v, "base") for v in variants if v.startswith("refined")]
    result = {
        "split": split if isinstance(split, str) else list(split),
        "sequences": [s.sequence for s in sequences],
        "root": str(root),
        "z_convention": VERSION,
        "point_level": {
            "scans": scan_keys,
            "sequences": len(sequences),
            "method": "each labelled point takes its voxel's label (models.point_eval); unlabelled / outlier "
            "ignored; mIoU over the classes present in the split's labelled points",
            "variants": {v: point_scores(point_m[v].sum(axis=0)) for v in variants},
            "bootstrap": bootstrap(point_m, point_scores, ("miou", "accuracy"), pairs=pairs, resamples=resamples),
        },
    }
    present = result["point_level"]["variants"][variants[0]]["present"]
    per_class = {
        v: {
            c: [float(x) for x in np.percentile(_per_class_draws(point_m[v], c, resamples), [2.5, 97.5])]
            for c in present
        }
        for v in variants
        if v in ("base", "refined_n1")
    }
    result["point_level"]["bootstrap"]["per_class_intervals"] = per_class
    if frame_keys:
        voxel_m = {v: np.stack(m) for v, m in voxel_m.items()}
        result["voxel_level"] = {
            "frames": frame_info,
            "sequences": len({k.split("/")[0] for k in frame_keys}),
            "method": "official semantics (models.metrics.SSCConfusion) on the accumulated target of the frame "
            "and its following scans, scored on the known region only (not invalid for the partial grid, "
            "not the official .invalid; the top v1.1 layer is unknown)",
            "variants": {v: voxel_scores(voxel_m[v].sum(axis=0)) for v in variants},
            "bootstrap": bootstrap(voxel_m, voxel_scores, ("miou", "completion_iou"), pairs=pairs, resamples=resamples),
        }
    return result


REAL_BANDS = Path(__file__).resolve().parent / "configs" / "baselines" / "height_bands_real_val.json"
"""The height-band rule fitted on validation sequence 09 (``gssc fit-bands --real-split val``)."""


def score_split(
    split: str | Sequence[str],
    base: str | Path | None = None,
    refiner: str | Path | None = None,
    *,
    base_weights: str = "live",
    refiner_weights: str = "ema",
    variants: Sequence[str] = VARIANTS,
    bands: str | Path | None = None,
    root: str | Path = SAMPLE_ROOT,
    resamples: int = 2000,
    progress: bool = True,
) -> dict:
    """:func:`evaluate_split` of a base and a refiner named by zoo name or directory (None: the deployment's),
    on the exact (eager) paths, with the weights named (``live`` / ``ema``; ``ema`` falls back to live where a
    card has none) and the height-band rule of ``bands`` (default :data:`REAL_BANDS`). Raises ValueError on an
    unknown variant or a sample that is not there, FileNotFoundError on a model that is not."""
    import torch

    from models.baselines import HeightBandRule
    from models.checkpoints import load_checkpoint
    from models.deployment import resolve_model_dir
    from models.pipeline import RefinementPipeline

    root = Path(root)
    if not (root / "velo_to_cam.tsv").is_file():
        raise ValueError(f"real sample not found: {root} (no velo_to_cam.tsv there)")
    variants = tuple(variants)
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown or not variants:
        raise ValueError(f"unknown variants {unknown}; choose from {', '.join(VARIANTS)}")
    base_dir = resolve_model_dir(base, "base")
    refiner_dir = resolve_model_dir(refiner, "refiner")
    base_module, base_card = load_checkpoint(base_dir, use_ema=base_weights == "ema")
    pipe = RefinementPipeline.from_pretrained(
        refiner_dir, use_ema=refiner_weights == "ema", base=None, execution_path="eager"
    )

    def run_base(occupancy: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            logits = base_module(torch.from_numpy(occupancy).float()[None, None])
        return logits.argmax(1)[0].to(torch.uint8).numpy()

    rule = HeightBandRule.read(bands or REAL_BANDS)
    predictor = Predictor(base=run_base, pipeline=pipe, bands=rule, variants=variants)
    with torch.no_grad():
        result = evaluate_split(split, predictor, root=root, resamples=resamples, progress=progress)
    result.update(
        base_model=base_card.name,
        base_weights=base_weights,
        refiner_model=pipe.card.name,
        refiner_weights=refiner_weights,
        height_bands=rule.to_dict(),
    )
    return result


def _per_class_draws(matrices: np.ndarray, name: str, resamples: int, seed: int = 0) -> list[float]:
    c = CLASS_NAMES.index(name)
    rng = np.random.default_rng(seed)
    n = matrices.shape[0]
    out = []
    for _ in range(resamples):
        m = matrices[rng.integers(0, n, n)].sum(axis=0)
        tp = m[c, c]
        union = m[:, c].sum() + m[c, :].sum() - tp
        out.append(100.0 * tp / union if union else 0.0)
    return out


def fit_real_bands(split: str | Sequence[str], root: str | Path = SAMPLE_ROOT):
    """The height-band rule fitted on the labelled points of a (validation) split's scans: per z layer the
    most frequent class of the voxels the labelled points fall in."""
    from models.baselines import HeightBandRule
    from models.point_eval import point_voxels
    from models.semkitti import RAW_TO_TRAIN

    def pairs():
        for seq in open_sequences(split, root):
            for fid in seq.scan_ids:
                points, semantic = seq.scan(fid)
                occupancy = seq.input_sweep(fid, VERSION)
                flat, which = point_voxels(points, VERSION)
                train = RAW_TO_TRAIN[np.clip(semantic[which].astype(np.int64), 0, RAW_TO_TRAIN.size - 1)]
                ok = (train != 255) & (train != 0)
                grid = np.zeros(occupancy.size, np.uint8)
                grid[flat[ok]] = train[ok]
                yield occupancy, grid.reshape(occupancy.shape)

    name = split if isinstance(split, str) else ",".join(split)
    return HeightBandRule.fit(pairs(), fitted_on=f"real sample, split {name} (labelled points, v1.1)")


# ---------------------------------------------------------------------------------------------
# Reports


def _fmt(v) -> str:
    return "–" if v is None else f"{v:.2f}"


def _ci(ci) -> str:
    return f"[{ci[0]:.2f}, {ci[1]:.2f}]"


def markdown(result: dict) -> str:
    """The report: one table per level (scores with intervals, per-class IoU)."""
    lines = [f"# Real scans, split {result['split']} (sequences {', '.join(result['sequences'])})", ""]
    pl = result["point_level"]
    boot = pl["bootstrap"]
    present = pl["variants"]["base"]["present"]
    lines += [
        f"## Point level: {len(pl['scans'])} scans, {pl['sequences']} sequence(s)",
        "",
        f"95 % intervals: bootstrap over the {boot['units']} scans ({boot['resamples']} resamples); the scans "
        f"of a sequence are one second of one street, so these intervals are over {pl['sequences']} place(s).",
        "",
        "| variant | point mIoU % | 95 % CI | accuracy % | 95 % CI | " + " | ".join(present) + " |",
        "|---|---:|---:|---:|---:|" + "---:|" * len(present),
    ]
    for v, s in pl["variants"].items():
        iv = boot["intervals"][v]
        lines.append(
            f"| {v} | {_fmt(s['miou'])} | {_ci(iv['miou'])} | {_fmt(s['accuracy'])} | {_ci(iv['accuracy'])} | "
            + " | ".join(_fmt(s["per_class"][c]) for c in present)
            + " |"
        )
    lines += ["", "| paired difference | point mIoU pp, 95 % CI | accuracy pp, 95 % CI |", "|---|---:|---:|"]
    for name, d in boot["paired"].items():
        lines.append(f"| {name} | {_ci(d['miou'])} | {_ci(d['accuracy'])} |")
    vl = result.get("voxel_level")
    if vl:
        vb = vl["bootstrap"]
        lines += [
            "",
            f"## Voxel level: {len(vl['frames'])} accumulated targets, {vl['sequences']} sequence(s)",
            "",
            "Official semantics within the known region of each partial target; 95 % intervals: bootstrap over "
            f"the {vb['units']} target frames.",
            "",
            "| variant | mIoU % | 95 % CI | completion IoU % | 95 % CI | precision % | recall % |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        for v, s in vl["variants"].items():
            iv = vb["intervals"][v]
            lines.append(
                f"| {v} | {_fmt(s['miou'])} | {_ci(iv['miou'])} | {_fmt(s['completion_iou'])} | "
                f"{_ci(iv['completion_iou'])} | {_fmt(s['precision'])} | {_fmt(s['recall'])} |"
            )
        lines += ["", "| paired difference | mIoU pp, 95 % CI | completion IoU pp, 95 % CI |", "|---|---:|---:|"]
        for name, d in vb["paired"].items():
            lines.append(f"| {name} | {_ci(d['miou'])} | {_ci(d['completion_iou'])} |")
    return "\n".join(lines) + "\n"


def plot_per_class(result: dict, path: str | Path) -> None:
    """A PNG: point-level IoU per present class for each variant (bars), base and refined with intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pl = result["point_level"]
    present = pl["variants"]["base"]["present"]
    variants = list(pl["variants"])
    width = 0.8 / len(variants)
    fig, ax = plt.subplots(figsize=(max(8, 0.7 * len(present) + 3), 4.5))
    x = np.arange(len(present))
    per_ci = pl["bootstrap"].get("per_class_intervals", {})
    for i, v in enumerate(variants):
        vals = [pl["variants"][v]["per_class"][c] or 0.0 for c in present]
        err = None
        if v in per_ci:
            lo = [vals[j] - per_ci[v][c][0] for j, c in enumerate(present)]
            hi = [per_ci[v][c][1] - vals[j] for j, c in enumerate(present)]
            err = [np.maximum(lo, 0), np.maximum(hi, 0)]
        ax.bar(x + (i - (len(variants) - 1) / 2) * width, vals, width, yerr=err, capsize=2, label=v)
    ax.set_xticks(x, present, rotation=45, ha="right")
    ax.set_ylabel("point IoU %")
    ax.set_title(
        f"real scans, split {result['split']}: {len(pl['scans'])} scans, {pl['sequences']} sequence(s) "
        "(bars: 95 % bootstrap over scans)"
    )
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


__all__ = [
    "NUM_CLASSES",
    "SPLITS",
    "VARIANTS",
    "Predictor",
    "bootstrap",
    "evaluate_split",
    "fit_real_bands",
    "markdown",
    "plot_per_class",
    "score_split",
]
