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
import functools
import json
import logging
import time
from pathlib import Path

import numpy as np

from clients.errors import UsageError
from models.baselines import DEFAULT_BANDS, HeightBandRule
from models.heldout import (
    COMPARISONS,
    ORDER,
    SceneScorer,
    markdown_tables,
    paired_bootstrap,
    per_class_plot,
    score_in_worker,
    update_cards,
)

log = logging.getLogger("gssc.heldout")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("heldout", help="score the default base and refiner on fresh synthetic scenes")
    p.add_argument("--scenes", type=int, required=True, help="number of held-out scenes")
    p.add_argument("--seed", type=int, required=True, help="synthesis seed (never used for training data)")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    p.add_argument("--plot", type=Path, default=None, help="write a per-class IoU bar chart (PNG) here")
    p.add_argument(
        "--base", default=None, help="base model: a directory or a zoo name (default: deployment.json's base)"
    )
    p.add_argument(
        "--refiner", default=None, help="refiner model: a directory or a zoo name (default: deployment.json's refiner)"
    )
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


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from models.checkpoints import ModelCard
    from models.deployment import resolve_model_dir
    from models.metrics import SSCScores

    if args.scenes < 1 or args.seed < 0:
        raise UsageError("--scenes must be >= 1 and --seed >= 0")
    if args.subset is not None and not 0 <= args.subset <= args.scenes:
        raise UsageError("--subset must lie in 0..--scenes (0: N=1 only)")
    if args.workers < 1:
        raise UsageError("--workers must be >= 1")
    if args.prepare_only and args.cache is None:
        raise UsageError("--prepare-only needs --cache DIR")
    try:  # a directory or a zoo name; None: the deployment's
        base_dir = resolve_model_dir(args.base, "base")
        refiner_dir = None if args.prepare_only else resolve_model_dir(args.refiner, "refiner")
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    base_card = ModelCard.read(base_dir)
    if args.prepare_only:
        refiner_dir, refiner_name = Path("."), None
    else:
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
        iterator = pool.map(functools.partial(score_in_worker, spec), jobs)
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
