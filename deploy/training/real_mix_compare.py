"""Point-level scores of several bases on one split of the real sample, with paired bootstrap intervals.

    python deploy/training/real_mix_compare.py --split val --json OUT.json --markdown OUT.md \
        LABEL=MODEL_DIR[:live|ema] ... [--pair A-B ...]

Every labelled scan of the split is fed its own input sweep (v1.1, as ``gssc realscans``) and each base's
labels are scored at the scan's labelled points (``models.point_eval``, the code ``gssc realscans`` uses);
the bootstrap resamples the scans, one resample serving every base, so a pair's interval is of the
difference on the same scans (``models.real_eval.bootstrap``). Written for the synthetic-mix arms of the
real base (``deploy/training/real_mix_ab.sh``); it scores bases, on the exact eager path, and the trivial rules."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from models.baselines import HeightBandRule, trivial_predictions
from models.checkpoints import load_checkpoint
from models.point_eval import PointConfusion
from models.real_eval import REAL_BANDS, VERSION, bootstrap, point_scores
from models.realdata import SAMPLE_ROOT, open_sequences


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bases", nargs="+", help="LABEL=MODEL_DIR[:live|ema]")
    parser.add_argument("--split", default="val")
    parser.add_argument("--pair", action="append", default=[], help="A-B: the paired difference A - B")
    parser.add_argument("--resamples", type=int, default=2000)
    parser.add_argument("--json", required=True)
    parser.add_argument("--markdown")
    args = parser.parse_args(argv)
    bases = {}
    for spec in args.bases:
        label, _, where = spec.partition("=")
        directory, _, weights = where.partition(":")
        weights = weights or "live"
        module, card = load_checkpoint(directory, use_ema=weights == "ema")
        bases[label] = (module.eval(), {"model": card.name, "directory": directory, "weights": weights})
    pairs = [tuple(p.split("-", 1)) for p in args.pair]
    for a, b in pairs:
        if a not in bases or b not in bases:
            raise SystemExit(f"--pair {a}-{b}: both must be labels of the bases ({', '.join(bases)})")
    sequences = open_sequences(args.split, SAMPLE_ROOT)
    # the trivial rules of `gssc realscans`, scored beside the bases (the height bands fitted on 09)
    rule = HeightBandRule.read(REAL_BANDS)
    infos = {label: info for label, (_, info) in bases.items()}
    infos.update({name: {"model": name, "weights": "rule"} for name in ("trivial_height_bands", "trivial_all_road")})
    matrices = {label: [] for label in infos}
    scans = []
    for seq in sequences:
        for fid in seq.scan_ids:
            points, semantic = seq.scan(fid)
            sweep = seq.input_sweep(fid, VERSION)
            scans.append(f"{seq.sequence}/{fid}")
            predictions = trivial_predictions(sweep, rule)
            for label, (module, _) in bases.items():
                with torch.inference_mode():
                    logits = module(torch.from_numpy(sweep).float()[None, None])
                predictions[label] = logits.argmax(1)[0].to(torch.uint8).numpy()
            for label in infos:
                confusion = PointConfusion()
                confusion.add(predictions[label], points, semantic, VERSION)
                matrices[label].append(confusion.matrix)
            print(f"{scans[-1]} scored", file=sys.stderr)
    stacked = {label: np.stack(m) for label, m in matrices.items()}
    result = {
        "split": args.split,
        "sequences": [s.sequence for s in sequences],
        "scans": scans,
        "method": "each labelled point takes its voxel's label (models.point_eval); bootstrap over scans, one "
        "resample for every base (models.real_eval.bootstrap)",
        "bases": infos,
        "scores": {label: point_scores(m.sum(axis=0)) for label, m in stacked.items()},
        "bootstrap": bootstrap(stacked, point_scores, ("miou", "accuracy"), pairs=pairs, resamples=args.resamples),
        "command": "python deploy/training/real_mix_compare.py " + " ".join(argv),
    }
    Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    lines = [
        f"Split {args.split} (sequences {', '.join(result['sequences'])}; {len(scans)} scans), point level; "
        "95 % bootstrap intervals over the scans.",
        "",
        "| base | model (weights) | point mIoU % [95 % CI] | point accuracy % [95 % CI] |",
        "|---|---|---:|---:|",
    ]
    intervals = result["bootstrap"]["intervals"]
    for label, scores in result["scores"].items():
        info = result["bases"][label]
        m, a = intervals[label]["miou"], intervals[label]["accuracy"]
        lines.append(
            f"| {label} | {info['model']} ({info['weights']}) | {scores['miou']:.2f} [{m[0]:.2f}, {m[1]:.2f}] "
            f"| {scores['accuracy']:.2f} [{a[0]:.2f}, {a[1]:.2f}] |"
        )
    if pairs:
        lines += ["", "| paired difference | point mIoU pp | [95 % CI] | point accuracy pp | [95 % CI] |"]
        lines.append("|---|---:|---:|---:|---:|")
        for a, b in pairs:
            ci = result["bootstrap"]["paired"][f"{a} - {b}"]
            dm = result["scores"][a]["miou"] - result["scores"][b]["miou"]
            da = result["scores"][a]["accuracy"] - result["scores"][b]["accuracy"]
            lines.append(
                f"| {a} − {b} | {dm:+.2f} | [{ci['miou'][0]:+.2f}, {ci['miou'][1]:+.2f}] | {da:+.2f} "
                f"| [{ci['accuracy'][0]:+.2f}, {ci['accuracy'][1]:+.2f}] |"
            )
    text = "\n".join(lines) + "\n"
    if args.markdown:
        Path(args.markdown).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
