"""``gssc heldout --scenes N --seed S [--json FILE]``: the held-out synthetic check of the default models.

Generates N fresh scenes with ``models.synthesis.generate_pair(S, i)`` (i = 0..N-1; pick a seed never
used for training data), runs the default base (``models/zoo/deployment.json``, EMA weights) and the
default refiner through ``models.pipeline.RefinementPipeline`` with N = 1, N = 4 and N = 1 + D₄, and
scores each with the official semantics (``SSCConfusion.add_raw`` on raw ids with the frame's
``.invalid`` mask: what ``gssc eval`` computes on files). Prints and (``--json``) writes ``base``,
``refined_n1``, ``refined_n4``, ``refined_n1_d4``, each with ``miou``, ``completion_iou`` and
``per_class`` (percent), plus a paired bootstrap 95 % interval over scenes of
(refined_n1 − base) mIoU and (``--plot``) a per-class bar chart.

``--cache DIR`` keeps each generated scene and its base prediction (``.npz``, keyed by seed, index,
a fingerprint of the generator's source (``models/synthesis/*.py``, so a changed generator never reuses
stale scenes) and the base's weights hash) so a second run, or a run after ``--prepare-only`` (generate + base, no
refiner), only runs the refiner. ``--subset K`` runs N = 4 and N = 1 + D₄ (4 and 8 denoiser forwards a scene) on the first K scenes
only, for machines where the whole set would take too long; the JSON records how many scenes each
variant saw, adds every variant scored on those same K scenes (``same_subset``), and the bootstrap
always uses every scene. ``scenes_from_cache`` counts the scenes whose scores a cache held (a rerun
of a finished command only re-aggregates)."""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from clients.errors import UsageError
from models.baselines import DEFAULT_BANDS, HeightBandRule, ablation_prediction, trivial_predictions
from models.heldout import paired_bootstrap, update_cards

log = logging.getLogger("gssc.heldout")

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


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("heldout", help="score the default base and refiner on fresh synthetic scenes")
    p.add_argument("--scenes", type=int, required=True, help="number of held-out scenes")
    p.add_argument("--seed", type=int, required=True, help="synthesis seed (never used for training data)")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    p.add_argument("--plot", type=Path, default=None, help="write a per-class IoU bar chart (PNG) here")
    p.add_argument("--base", default=None, help="base model directory (default: deployment.json's base)")
    p.add_argument("--refiner", default=None, help="refiner model directory (default: deployment.json's refiner)")
    p.add_argument(
        "--subset",
        type=int,
        default=None,
        help="run N=4 and N=1+D4 on the first K scenes only (default: every scene; 0: none)",
    )
    p.add_argument("--cache", type=Path, default=None, help="directory caching scenes and base predictions")
    p.add_argument(
        "--prepare-only", action="store_true", help="with --cache: generate the scenes and run the base only, then stop"
    )
    p.add_argument("--workers", type=int, default=1, help="worker processes (each single-threaded when > 1)")
    p.add_argument("--markdown", type=Path, default=None, help="write the result tables (Markdown) here")
    p.add_argument(
        "--update-cards",
        action="store_true",
        help="write the measured metrics (and the data they were measured on) into both model cards",
    )
    p.add_argument("--bootstrap", type=int, default=2000, help="bootstrap resamples (default 2000)")
    p.add_argument("--bootstrap-seed", type=int, default=0)
    p.add_argument(
        "--bands",
        type=Path,
        default=DEFAULT_BANDS,
        help="the height-band rule (fitted on a validation seed by `gssc fit-bands`; default "
        "models/configs/baselines/height_bands.json)",
    )
    p.set_defaults(func=run)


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
def _process_scorer(spec: tuple) -> SceneScorer:
    """This worker process's scorer for ``spec`` (the arguments of :meth:`SceneScorer.load`), loaded on
    its first scene and kept for the next ones."""
    return SceneScorer.load(*spec)


def _score_in_worker(spec: tuple, job: tuple[int, int, bool]) -> dict:
    return _process_scorer(spec).score_scene(job)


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


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from models.checkpoints import ModelCard
    from models.deployment import deployment_model_dir
    from models.metrics import SSCScores

    if args.scenes < 1 or args.seed < 0:
        raise UsageError("--scenes must be >= 1 and --seed >= 0")
    if args.subset is not None and not 0 <= args.subset <= args.scenes:
        raise UsageError("--subset must lie in 0..--scenes (0: N=1 only)")
    if args.workers < 1:
        raise UsageError("--workers must be >= 1")
    if args.prepare_only and args.cache is None:
        raise UsageError("--prepare-only needs --cache DIR")
    base_dir = Path(args.base) if args.base else deployment_model_dir("base")
    base_card = ModelCard.read(base_dir)
    if args.prepare_only:
        refiner_dir, refiner_name = Path("."), None
    else:
        refiner_dir = Path(args.refiner) if args.refiner else deployment_model_dir("refiner")
        refiner_name = ModelCard.read(refiner_dir).name
    subset = args.scenes if args.subset is None else args.subset
    log.info(
        "heldout: %d scenes of seed %d; base %s, refiner %s; N=4 and N=1+D4 on %d scenes",
        args.scenes,
        args.seed,
        base_card.name,
        refiner_name,
        subset,
    )
    jobs = [(args.seed, i, i < subset) for i in range(args.scenes)]
    started = time.time()
    results_per_scene: list[dict] = []
    threads = 1 if args.workers > 1 else None
    cache = str(args.cache) if args.cache else None
    bands = str(args.bands) if args.bands else None
    if bands and not Path(bands).is_file():
        raise UsageError(f"--bands {bands}: no such file (fit one with `gssc fit-bands`)")
    if args.workers == 1:
        scorer = SceneScorer.load(str(base_dir), str(refiner_dir), None, cache, args.prepare_only, bands)
        iterator = map(scorer.score_scene, jobs)
        pool = None
    else:
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(args.workers)
        spec = (str(base_dir), str(refiner_dir), threads, cache, args.prepare_only, bands)
        iterator = pool.map(functools.partial(_score_in_worker, spec), jobs)
    try:
        for res in tqdm(iterator, total=len(jobs), desc="heldout", unit="scene"):
            results_per_scene.append(res)
    finally:
        if pool is not None:
            pool.shutdown()
    results_per_scene.sort(key=lambda r: r["index"])
    if args.prepare_only:
        print(f"prepared {len(results_per_scene)} scenes and base predictions in {args.cache}")
        return 0

    out: dict = {
        "scenes": args.scenes,
        "seed": args.seed,
        "subset_n4_d4": subset,
        "base_model": base_card.name,
        "refiner_model": refiner_name,
        "data": f"gssc heldout: models.synthesis.generate_pair(seed={args.seed}, index=0..{args.scenes - 1}), "
        f"official scoring with each scene's .invalid mask",
    }
    if bands:
        out["height_bands"] = HeightBandRule.read(bands).to_dict()
    for name in ORDER:
        mats = [r["confusion"][name] for r in results_per_scene if name in r["confusion"]]
        if mats:
            scores = SSCScores.from_confusion(np.sum(mats, axis=0), frames=len(mats)).to_dict()
            out[name] = scores
    out["bootstrap"] = {}
    for a, b in COMPARISONS:
        if a in out and b in out:
            mats_a = np.stack([r["confusion"][a] for r in results_per_scene])
            mats_b = np.stack([r["confusion"][b] for r in results_per_scene])
            out["bootstrap"][f"{a}_minus_{b}"] = paired_bootstrap(mats_b, mats_a, args.bootstrap, args.bootstrap_seed)
    out["bootstrap_refined_n1_minus_base"] = out["bootstrap"]["refined_n1_minus_base"]
    if 0 < subset < args.scenes:
        # every variant on the same first `subset` scenes, so N = 4 and N = 1 + D4 compare like with like
        first = [r for r in results_per_scene if r["index"] < subset]
        out["same_subset"] = {
            "scenes": subset,
            **{
                name: SSCScores.from_confusion(
                    np.sum([r["confusion"][name] for r in first], axis=0), frames=len(first)
                ).to_dict()
                for name in ORDER
                if all(name in r["confusion"] for r in first)
            },
        }
    out["scenes_from_cache"] = sum(1 for r in results_per_scene if r.get("cached"))
    timing_keys = sorted({k for r in results_per_scene for k in r["timings"]})
    out["mean_seconds_per_scene"] = {
        k: float(np.mean([r["timings"][k] for r in results_per_scene if k in r["timings"]])) for k in timing_keys
    }
    out["wall_seconds"] = time.time() - started

    for name in ORDER:
        if name in out:
            s = out[name]
            print(
                f"{name:>22}: mIoU {s['miou']:6.2f}  completion IoU {s['completion_iou']:6.2f}  ({s['frames']} scenes)"
            )
    if "same_subset" in out:
        print(f"on the same first {out['same_subset']['scenes']} scenes:")
        for name in ORDER:
            if name in out["same_subset"]:
                s = out["same_subset"][name]
                print(f"{name:>22}: mIoU {s['miou']:6.2f}  completion IoU {s['completion_iou']:6.2f}")
    for key, b in out["bootstrap"].items():
        print(
            f"{key} mIoU: {b['delta_miou']:+.2f} pp, paired bootstrap 95% CI "
            f"[{b['ci95'][0]:+.2f}, {b['ci95'][1]:+.2f}] over {b['scenes']} scenes"
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.json}")
    if args.plot:
        print(f"wrote {per_class_plot(out, args.plot)}")
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(markdown_tables(out))
        print(f"wrote {args.markdown}")
    if args.update_cards:
        update_cards(out, base_dir, refiner_dir)
        print(f"updated the model cards of {base_dir} and {refiner_dir}")
    return 0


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
