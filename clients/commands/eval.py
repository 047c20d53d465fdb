"""`gssc eval`: score a prediction folder exactly like the official SemanticKITTI
``evaluate_completion.py`` (same printed result lines, same ``scores.txt``), plus VRU-IoU and
SC-mIoU in the optional JSON report."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from models.metrics import evaluate_predictions, load_sc_tiers
from models.semkitti import SPLITS, FormatError, MissingFilesError

logger = logging.getLogger(__name__)

RESULTS_BANNER = "\n  ========================== RESULTS ==========================  "


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "eval",
        help="score SSC predictions with the official SemanticKITTI semantics",
        description=(
            "Score <predictions>/sequences/XX/predictions/NNNNNN.label (uint16 RAW ids) against "
            "<dataset>/sequences/XX/voxels/NNNNNN.{label,invalid}. Prints the official result lines, "
            "writes <output>/scores.txt (official YAML keys) and optionally a JSON report."
        ),
    )
    p.add_argument("--dataset", "-d", required=True, type=Path, help="SemanticKITTI root (holds sequences/)")
    p.add_argument("--predictions", "-p", type=Path, default=None,
                   help="prediction root with the same layout (default: the dataset root)")
    p.add_argument("--split", "-s", choices=sorted(SPLITS), default="valid", help="split to score (default: valid)")
    p.add_argument("--sequences", nargs="+", default=None, metavar="SEQ",
                   help="score these sequences instead of the split's (e.g. 08)")
    p.add_argument("--output", type=Path, default=Path("."), help="directory for scores.txt (default: .)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE",
                   help="also write a JSON report (percent): miou, completion_iou, precision, recall, "
                        "per_class, vru_iou, sc_miou, frames")
    p.add_argument("--sc-tiers", type=Path, default=None, metavar="YAML",
                   help="SC-mIoU hazard tiers (default: the project's own models/configs/sc_tiers.yaml)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        tiers = load_sc_tiers(args.sc_tiers) if args.sc_tiers is not None else None
        scores = evaluate_predictions(
            args.dataset, args.predictions, split=args.split, sequences=args.sequences,
            sc_tiers=tiers, progress=not args.no_progress,
        )
    except (MissingFilesError, FormatError, FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(RESULTS_BANNER)
    print("\n".join(scores.official_lines()))
    path = scores.write_scores_txt(args.output)
    logger.info("wrote %s", path)
    report = scores.to_dict()
    logger.info("VRU-IoU = %.2f  SC-mIoU = %.2f (project tiers%s)  frames = %d",
                report["vru_iou"], report["sc_miou"] if report["sc_miou"] is not None else float("nan"),
                "" if args.sc_tiers is None else f" from {args.sc_tiers}", report["frames"])
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        logger.info("wrote %s", args.json)
    return 0
