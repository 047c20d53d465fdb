"""`gssc fit-bands` (the height-band trivial rule, fitted on a validation root) and `gssc realscans`
(the default models and the trivial rules at the labelled points of real scans)."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from clients.errors import UsageError

log = logging.getLogger("gssc.baselines")

REAL_DEFAULT = Path(__file__).resolve().parents[3] / "shared" / "data" / "real" / "semantickitti_mini_v1.0"
# the height-band rule fitted on the real validation sequence 09 (`gssc fit-bands --real-split val`)


def add_parser(subparsers) -> None:
    f = subparsers.add_parser(
        "fit-bands",
        help="fit the height-band trivial rule (one class per z layer) on a validation root",
        description="For each z layer, the most frequent occupied class among the observed voxels of every frame "
        "under --root (voxels/*.bin and *.label). Fit it on a validation seed, never on a held-out one.",
    )
    f.add_argument("--root", type=Path, default=None, help="SemanticKITTI root with labels (e.g. data/ps3_v2_val)")
    f.add_argument(
        "--real-split",
        choices=("train", "val"),
        default=None,
        help="instead of --root: the labelled points of a split of the real sample (models.real_eval)",
    )
    f.add_argument("--sequences", nargs="+", default=None, help="sequences to read (default: every one)")
    f.add_argument("--out", type=Path, required=True, help="write the rule (JSON) here")
    f.set_defaults(func=run_fit)

    r = subparsers.add_parser(
        "realscans",
        help="score the default models and the trivial rules at the labelled points of real scans",
        description="Every frame under --real with velodyne/*.bin, labels/*.label and voxels/*.bin: the sweep "
        "(shifted to --z-convention), the base, the refiner at N = 1, the refiner on an empty base, "
        "and the trivial rules, each scored at the labelled points (models.point_eval).",
    )
    r.add_argument("--real", type=Path, default=REAL_DEFAULT, help="real root (default ../shared/data/real/...v1.0)")
    r.add_argument("--base", default=None, help="base model directory (default: deployment.json's base)")
    r.add_argument("--refiner", default=None, help="refiner model directory (default: deployment.json's refiner)")
    r.add_argument(
        "--bands", type=Path, default=None, help="height-band rule (default models/configs/baselines/height_bands.json)"
    )
    r.add_argument(
        "--z-convention",
        choices=("v1.0", "v1.1"),
        default="v1.1",
        help="grid convention the models were trained in (default v1.1, the synthetic pairs')",
    )
    r.add_argument(
        "--split",
        choices=("train", "val", "heldout"),
        default=None,
        help="score a split of the real sample (--sample) at point and voxel level, with bootstrap intervals "
        "(models.real_eval); without it, the labelled frames of --real at point level only",
    )
    r.add_argument(
        "--sample",
        type=Path,
        default=None,
        help="the real sample root (default ../shared/data/real/semantickitti_sample_v1.0)",
    )
    r.add_argument(
        "--base-weights",
        choices=("live", "ema"),
        default="ema",
        help="with --split: the base's weights (ema falls back to live where a card has no EMA)",
    )
    r.add_argument("--refiner-weights", choices=("live", "ema"), default="ema", help="with --split: the refiner's")
    r.add_argument(
        "--variants",
        default=",".join(
            ("base", "refined_n1", "refined_n1_d4", "refined_n1_empty_base", "trivial_height_bands", "trivial_all_road")
        ),
        help="with --split: comma-separated variants to score",
    )
    r.add_argument("--resamples", type=int, default=2000, help="with --split: bootstrap resamples")
    r.add_argument("--png", type=Path, default=None, help="with --split: write the per-class plot here")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--json", type=Path, default=None, help="write the results here")
    r.add_argument("--markdown", type=Path, default=None, help="write the result table here")
    r.set_defaults(func=run_realscans)


def run_fit(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from models.baselines import HeightBandRule
    from models.semkitti import list_frames, raw_to_train, read_bits, read_labels

    if (args.root is None) == (args.real_split is None):
        raise UsageError("give exactly one of --root and --real-split")
    if args.real_split is not None:
        from models.real_eval import fit_real_bands

        rule = fit_real_bands(args.real_split)
        print(" ".join(rule.to_dict()["names"]))
        _write(args.out, json.dumps(rule.to_dict(), indent=2) + "\n")
        return 0
    try:
        frames = list_frames(
            args.root,
            "train",
            args.sequences or sorted(p.name for p in (args.root / "sequences").iterdir()),
            require=["occupancy", "label"],
        )
    except (FileNotFoundError, ValueError) as exc:  # no such root or sequence, a frame without labels
        raise UsageError(str(exc)) from None
    if not frames:
        raise UsageError(f"no labelled frames under {args.root}")

    def pairs():
        for fr in tqdm(frames, desc="fit-bands", unit="frame"):
            yield read_bits(fr.occupancy_path), raw_to_train(read_labels(fr.label_path))

    rule = HeightBandRule.fit(
        pairs(), fitted_on=f"{args.root.name}: {len(frames)} frames ({frames[0].key}..{frames[-1].key})"
    )
    synth = args.root / "synth.json"
    if synth.exists():
        info = json.loads(synth.read_text())
        rule.fitted_on += f", seed {info.get('seed')}, generator {info.get('generator')}"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rule.to_dict(), indent=2) + "\n")
    print(" ".join(rule.to_dict()["names"]))
    print(f"wrote {args.out}")
    return 0


REAL_VARIANTS = (
    "base",
    "refined_n1",
    "refined_n1_empty_base",
    "trivial_height_bands",
    "trivial_all_road",
    "trivial_height_bands_oracle",
)


def run_realscans(args: argparse.Namespace) -> int:
    if args.split is not None:
        return run_split(args)
    import torch

    from models.baselines import DEFAULT_BANDS, HeightBandRule, ablation_prediction, trivial_predictions
    from models.checkpoints import load_checkpoint
    from models.deployment import deployment_model_dir
    from models.pipeline import RefinementPipeline
    from models.point_eval import PointConfusion, labelled_scans, point_voxels
    from models.semkitti import RAW_TO_TRAIN

    if not args.real.is_dir():
        raise UsageError(f"real data root not found: {args.real} (pass --real)")
    scans = labelled_scans(args.real, version=args.z_convention)
    if not scans:
        raise UsageError(f"no labelled scans (velodyne + labels + voxels) under {args.real}")
    bands = HeightBandRule.read(args.bands or DEFAULT_BANDS)
    # the oracle: the same kind of rule fitted on these very scans' labelled points (an upper bound of
    # the rule, not a fair baseline; reported to show how much the height alone explains)
    counts = []
    for s in scans:
        flat, which = point_voxels(s.points, args.z_convention)
        grid = np.zeros(s.occupancy.size, np.uint8)
        train = RAW_TO_TRAIN[s.semantic[which].astype(np.int64)]
        ok = (train != 255) & (train != 0)
        grid[flat[ok]] = train[ok]
        counts.append((s.occupancy, grid.reshape(s.occupancy.shape)))
    oracle = HeightBandRule.fit(counts, fitted_on="the labelled real scans themselves (oracle)")

    base_dir = Path(args.base) if args.base else deployment_model_dir("base")
    refiner_dir = Path(args.refiner) if args.refiner else deployment_model_dir("refiner")
    base, base_card = load_checkpoint(base_dir, use_ema=True)
    pipe = RefinementPipeline.from_pretrained(refiner_dir, base=base, execution_path="eager")
    refiner_card = pipe.card
    confs = {v: PointConfusion() for v in REAL_VARIANTS}
    for s in scans:
        with torch.inference_mode():
            base_labels = base(torch.from_numpy(s.occupancy).float()[None, None]).argmax(1)[0].to(torch.uint8).numpy()
            refined = pipe(occupancy=s.occupancy, base_labels=base_labels, steps=1, tta="none").labels
            empty = ablation_prediction(pipe, s.occupancy)
        preds = {
            "base": base_labels,
            "refined_n1": refined,
            "refined_n1_empty_base": empty,
            **trivial_predictions(s.occupancy, bands),
            "trivial_height_bands_oracle": oracle(s.occupancy),
        }
        for v in REAL_VARIANTS:
            confs[v].add(preds[v], s.points, s.semantic, args.z_convention)
        log.info("%s: %d points", s.key, s.points.shape[0])
    out = {
        "scans": [s.key for s in scans],
        "real_root": str(args.real),
        "z_convention": args.z_convention,
        "base_model": base_card.name,
        "refiner_model": refiner_card.name,
        "height_bands": bands.to_dict(),
        "height_bands_oracle": oracle.to_dict(),
        "method": "models.point_eval: each labelled point takes its voxel's label; official label map, "
        "unlabelled/outlier ignored; mIoU over the classes present",
        "variants": {v: confs[v].scores() for v in REAL_VARIANTS},
    }
    fair = ("trivial_height_bands", "trivial_all_road")
    best = max(fair, key=lambda v: out["variants"][v]["miou"])
    out["best_trivial"] = best
    for v in ("base", "refined_n1"):
        out[f"{v}_minus_best_trivial"] = out["variants"][v]["miou"] - out["variants"][best]["miou"]
    for v in REAL_VARIANTS:
        s = out["variants"][v]
        print(f"{v:>28}: point mIoU {s['miou']:6.2f}  accuracy {s['accuracy']:6.2f}  ({s['points_scored']} points)")
    print(
        f"best fair trivial rule: {best}; base {out['base_minus_best_trivial']:+.2f} pp, "
        f"refined N=1 {out['refined_n1_minus_best_trivial']:+.2f} pp"
    )
    if args.json:
        _write(args.json, json.dumps(out, indent=2) + "\n")
    if args.markdown:
        _write(args.markdown, realscans_markdown(out))
    return 0


def realscans_markdown(out: dict) -> str:
    f = lambda v: "–" if v is None else f"{v:.2f}"  # noqa: E731
    present = out["variants"]["base"]["present"]
    lines = [
        "| variant | point mIoU % | accuracy % | " + " | ".join(present) + " |",
        "|---|---:|---:|" + "---:|" * len(present),
    ]
    for v, s in out["variants"].items():
        lines.append(
            f"| {v} | {f(s['miou'])} | {f(s['accuracy'])} | " + " | ".join(f(s["per_class"][c]) for c in present) + " |"
        )
    return "\n".join(lines) + "\n"


def run_split(args: argparse.Namespace) -> int:
    """``gssc realscans --split NAME``: :func:`models.real_eval.score_split` over a split of the real sample."""
    from models import real_eval
    from models.realdata import SAMPLE_ROOT

    try:
        result = real_eval.score_split(
            args.split,
            args.base,
            args.refiner,
            base_weights=args.base_weights,
            refiner_weights=args.refiner_weights,
            variants=[v.strip() for v in args.variants.split(",") if v.strip()],
            bands=args.bands,
            root=args.sample or SAMPLE_ROOT,
            resamples=args.resamples,
            progress=not args.no_progress,
        )
    except (ValueError, FileNotFoundError) as exc:
        raise UsageError(str(exc)) from None
    result["command"] = "gssc realscans " + " ".join(_argv_tail())
    pl = result["point_level"]
    for v, s in pl["variants"].items():
        ci = pl["bootstrap"]["intervals"][v]["miou"]
        print(f"{v:>24}: point mIoU {s['miou']:6.2f} [{ci[0]:.2f}, {ci[1]:.2f}]  accuracy {s['accuracy']:6.2f}")
    for v, s in result.get("voxel_level", {}).get("variants", {}).items():
        print(f"{v:>24}: voxel mIoU {s['miou']:6.2f}  completion IoU {s['completion_iou']:6.2f}")
    if args.json:
        _write(args.json, json.dumps(result, indent=2) + "\n")
    if args.markdown:
        _write(args.markdown, real_eval.markdown(result))
    if args.png:
        real_eval.plot_per_class(result, args.png)
        print(f"wrote {args.png}")
    return 0


def _argv_tail() -> list[str]:
    import sys

    argv = sys.argv[1:]
    return argv[argv.index("realscans") + 1 :] if "realscans" in argv else argv


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    print(f"wrote {path}")
