"""The held-out synthetic check (``gssc heldout`` parses its arguments and runs these): scoring its scenes,
its statistics and its record in the model cards.

- :class:`SceneScorer`: one scene generated (or read from the cache), run through the base and the
  refinement pipeline's variants (:data:`VARIANTS`, the ablation, the trivial predictions) and scored
  with the official semantics; :func:`score_in_worker` does it in a worker process.
- :func:`markdown_tables`, :func:`per_class_plot`: a result as Markdown tables and a per-class chart.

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

import dataclasses
import functools
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from models.baselines import HeightBandRule, ablation_prediction, trivial_predictions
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


# ---------------------------------------------------------------------------------------------------
# scoring scenes (gssc heldout runs these, in one process or several)

VARIANTS = {  # name -> (steps, tta); "base" is the base alone
    "refined_n1": (1, "none"),
    "refined_n4": (4, "none"),
    "refined_n1_d4": (1, "d4"),
}
# scored on every scene, with the same code as the models
ABLATION = "refined_n1_empty_base"  # the same refiner, N = 1, on an all-empty base prediction
TRIVIAL = ("trivial_height_bands", "trivial_all_road")  # the input copied: one class per z layer / road
ALWAYS = ("base", "refined_n1", ABLATION) + TRIVIAL
ORDER = ("base", "refined_n1", "refined_n4", "refined_n1_d4", ABLATION) + TRIVIAL
# paired bootstrap intervals (a - b) reported by the command
COMPARISONS = (
    ("refined_n1", "base"),
    ("refined_n1", ABLATION),
    ("base", "trivial_height_bands"),
    ("base", "trivial_all_road"),
)


@dataclasses.dataclass
class SceneScorer:
    """Everything scoring a scene needs, loaded once per process (:meth:`load`): the base module
    (occupancy ``[1, 1, X, Y, Z]`` float -> logits ``[1, 20, X, Y, Z]``), the refinement pipeline (None
    with ``prepare_only``), the cache folder, the height-band rule, and the 12-hex-digit fingerprints
    of the generator and the weights that key the cache."""

    base: Any
    base_hash: str
    generator_hash: str
    cache: Path | None = None
    prepare_only: bool = False
    bands: HeightBandRule | None = None
    pipe: Any = None
    refiner_hash: str | None = None

    @classmethod
    def load(
        cls,
        base_dir: str,
        refiner_dir: str,
        threads: int | None,
        cache: str | None = None,
        prepare_only: bool = False,
        bands: str | None = None,
    ) -> "SceneScorer":
        """Load the base (EMA weights) and, unless ``prepare_only``, the refiner's pipeline; ``threads``:
        torch threads of this process (None: torch's default)."""
        import torch

        from models.checkpoints import load_checkpoint
        from models.pipeline import RefinementPipeline

        if threads:
            torch.set_num_threads(threads)
        base, base_card = load_checkpoint(base_dir, use_ema=True)
        scorer = cls(
            base=base,
            base_hash=base_card.files.get("model_ema.safetensors", base_card.files.get("model.safetensors", ""))[:12],
            generator_hash=generator_fingerprint(),
            cache=Path(cache) if cache else None,
            prepare_only=prepare_only,
            bands=HeightBandRule.read(bands) if bands else None,
        )
        if not prepare_only:
            # exact float32 eager (the refiner, and the base used as it is): the held-out numbers are the reference's
            scorer.pipe = RefinementPipeline.from_pretrained(refiner_dir, base=base, execution_path="eager")
            refiner_card = scorer.pipe.card
            scorer.refiner_hash = refiner_card.files.get(
                "model_ema.safetensors", refiner_card.files.get("model.safetensors", "")
            )[:12]
        return scorer

    def scene_and_base(
        self, seed: int, index: int, timings: dict
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(labels uint8, occupancy bool, invalid bool, base_labels uint8), each ``[X, Y, Z]``, of scene
        ``index``, from the cache when present, else generated and run through the base (and cached);
        ``timings`` gets the seconds of ``generate`` and ``base`` when they ran."""
        import torch

        from models.synthesis.pairs import generate_pair

        cache = self.cache
        key = f"seed{seed}_{index:06d}_gen{self.generator_hash}_base{self.base_hash}"
        path = cache / f"{key}.npz" if cache else None
        if path is not None and path.exists():
            with np.load(path) as z:
                shape = tuple(z["shape"])
                unpack = lambda a: np.unpackbits(a)[: int(np.prod(shape))].reshape(shape).astype(bool)  # noqa: E731
                return z["labels"], unpack(z["occupancy"]), unpack(z["invalid"]), z["base_labels"]
        t = time.perf_counter()
        pair = generate_pair(seed, index)
        timings["generate"] = time.perf_counter() - t
        t = time.perf_counter()
        with torch.inference_mode():
            occ = torch.from_numpy(pair.occupancy).float()[None, None]
            base_labels = self.base(occ).argmax(dim=1)[0].to(torch.uint8).numpy()
        timings["base"] = time.perf_counter() - t
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.name + ".tmp.npz")
            np.savez_compressed(
                tmp,
                labels=pair.labels,
                occupancy=np.packbits(pair.occupancy),
                invalid=np.packbits(pair.invalid),
                base_labels=base_labels,
                shape=np.array(pair.labels.shape),
            )
            os.replace(tmp, path)
        return pair.labels, pair.occupancy, pair.invalid, base_labels

    def score_scene(self, job: tuple[int, int, bool]) -> dict:
        """Generate scene ``index`` of ``seed`` (``job`` = (seed, index, all_variants)), run every variant,
        return per-variant confusion matrices (int64 ``[20, 20]``) and timings (seconds)."""
        import torch

        from models.metrics import SSCConfusion
        from models.semkitti import train_to_raw

        seed, index, all_variants = job
        out: dict = {"index": index, "confusion": {}, "timings": {}}
        cache = self.cache
        scores_path = None
        if cache is not None and not self.prepare_only:
            # per-scene scores of this (base, refiner) pair, so an interrupted run loses nothing
            scores_path = cache / (
                f"scores_seed{seed}_{index:06d}_gen{self.generator_hash}"
                f"_base{self.base_hash}_ref{self.refiner_hash}.json"
            )
            if scores_path.exists():
                saved = json.loads(scores_path.read_text())
                wanted = (set(VARIANTS) | set(ALWAYS)) if all_variants else set(ALWAYS)
                if wanted <= set(saved["confusion"]):
                    saved["confusion"] = {k: np.asarray(saved["confusion"][k], dtype=np.int64) for k in wanted}
                    saved["cached"] = True
                    return saved
        labels, occupancy, invalid, base_labels = self.scene_and_base(seed, index, out["timings"])
        if self.prepare_only:
            return out
        pipe = self.pipe
        target_raw = train_to_raw(labels)

        def score(name: str, pred: np.ndarray) -> None:
            conf = SSCConfusion()
            conf.add_raw(train_to_raw(pred), target_raw, invalid, source=f"scene {index} ({name})")
            out["confusion"][name] = conf.matrix

        score("base", base_labels)
        for name, pred in trivial_predictions(occupancy, self.bands).items():
            score(name, pred)
        with torch.inference_mode():
            for name, (steps, tta) in VARIANTS.items():
                if name != "refined_n1" and not all_variants:
                    continue
                t = time.perf_counter()
                res = pipe(occupancy=occupancy, base_labels=base_labels, steps=steps, tta=tta)
                out["timings"][name] = time.perf_counter() - t
                score(name, res.labels)
            score(ABLATION, ablation_prediction(pipe, occupancy))
        if scores_path is not None:
            tmp = scores_path.with_name(scores_path.name + ".tmp")
            tmp.write_text(json.dumps({**out, "confusion": {k: v.tolist() for k, v in out["confusion"].items()}}))
            os.replace(tmp, scores_path)
        return out


@functools.lru_cache(maxsize=1)
def process_scorer(spec: tuple) -> SceneScorer:
    """This worker process's scorer for ``spec`` (the arguments of :meth:`SceneScorer.load`), loaded on
    its first scene and kept for the next ones."""
    return SceneScorer.load(*spec)


def score_in_worker(spec: tuple, job: tuple[int, int, bool]) -> dict:
    return process_scorer(spec).score_scene(job)


def generator_fingerprint() -> str:
    """12 hex digits of the sha256 over the sources of ``models/synthesis`` (sorted by name)."""
    import hashlib

    import models.synthesis

    digest = hashlib.sha256()
    for path in sorted(Path(models.synthesis.__file__).parent.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:12]


def per_class_plot(results: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results["base"]["per_class"])
    variants = [v for v in ORDER if v in results]
    width = 0.8 / len(variants)
    fig, ax = plt.subplots(figsize=(14, 4.5))
    x = np.arange(len(names))
    for k, v in enumerate(variants):
        vals = [results[v]["per_class"][n] or 0.0 for n in names]
        label = f"{v} (mIoU {results[v]['miou']:.2f}, {results[v]['frames']} scenes)"
        ax.bar(x + (k - (len(variants) - 1) / 2) * width, vals, width, label=label)
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=45, ha="right")
    ax.set_ylabel("IoU (%)")
    ax.set_title(f"Held-out synthetic scenes (seed {results['seed']}): per-class IoU, base vs S²D² refined")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def markdown_tables(out: dict) -> str:
    """The summary and per-class tables of a result (percent, 2 decimals)."""
    variants = [v for v in ORDER if v in out]
    f = lambda v: "–" if v is None else f"{v:.2f}"  # noqa: E731
    lines = ["| variant | scenes | mIoU | completion IoU | precision | recall |", "|---|---|---|---|---|---|"]
    for v in variants:
        s = out[v]
        lines.append(
            f"| {v} | {s['frames']} | {f(s['miou'])} | {f(s['completion_iou'])} | {f(s['precision'])} | {f(s['recall'])} |"
        )
    lines += ["", "| comparison (mIoU) | difference | paired bootstrap 95 % |", "|---|---:|---|"]
    for key, b in out["bootstrap"].items():
        lines.append(
            f"| {key.replace('_minus_', ' − ')} | **{b['delta_miou']:+.2f} pp** | "
            f"[{b['ci95'][0]:+.2f}, {b['ci95'][1]:+.2f}] ({b['scenes']} scenes, {b['resamples']} resamples) |"
        )
    lines.append("")
    same = out.get("same_subset")
    if same:
        lines += [
            f"On the same first {same['scenes']} scenes (where N = 4 and N = 1 + D₄ ran):",
            "",
            "| variant | mIoU | completion IoU | precision | recall |",
            "|---|---|---|---|---|",
        ]
        for v in (v for v in ORDER if v in same):
            s = same[v]
            lines.append(
                f"| {v} | {f(s['miou'])} | {f(s['completion_iou'])} | {f(s['precision'])} | {f(s['recall'])} |"
            )
        lines.append("")
    lines += ["| class | " + " | ".join(variants) + " |", "|---|" + "---|" * len(variants)]
    for name in out["base"]["per_class"]:
        lines.append(f"| {name} | " + " | ".join(f(out[v]["per_class"][name]) for v in variants) + " |")
    return "\n".join(lines) + "\n"
