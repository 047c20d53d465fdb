"""`gssc eval`: score a prediction folder exactly like the official SemanticKITTI
``evaluate_completion.py`` (same printed result lines, same ``scores.txt``), plus VRU-IoU and
SC-mIoU in the optional JSON report."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from clients.errors import UsageError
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
    p.add_argument(
        "--predictions",
        "-p",
        type=Path,
        default=None,
        help="prediction root with the same layout (default: the dataset root)",
    )
    p.add_argument("--split", "-s", choices=sorted(SPLITS), default="valid", help="split to score (default: valid)")
    p.add_argument(
        "--sequences",
        nargs="+",
        default=None,
        metavar="SEQ",
        help="score these sequences instead of the split's (e.g. 08)",
    )
    p.add_argument("--output", type=Path, default=Path("."), help="directory for scores.txt (default: .)")
    p.add_argument(
        "--json",
        type=Path,
        default=None,
        metavar="FILE",
        help="also write a JSON report (percent): miou, completion_iou, precision, recall, "
        "per_class, vru_iou, sc_miou, frames",
    )
    p.add_argument(
        "--sc-tiers",
        type=Path,
        default=None,
        metavar="YAML",
        help="SC-mIoU hazard tiers (default: the project's own models/configs/sc_tiers.yaml)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument(
        "--points",
        action="store_true",
        help="point-level mode: score each prediction at the labelled points of its frame's scan "
        "(velodyne/*.bin + labels/*.label): each point takes its voxel's label, the official "
        "label map applies, unlabelled and outlier points are ignored; per-class IoU and the "
        "mIoU over the classes present (no voxel ground truth needed)",
    )
    p.add_argument(
        "--z-convention",
        choices=("v1.0", "v1.1"),
        default="v1.0",
        help="with --points: the grid convention of the predictions (default v1.0, the convention "
        "of predictions made from SemanticKITTI v1.0 voxels/*.bin)",
    )
    p.set_defaults(func=run)


def run_points(args: argparse.Namespace) -> int:
    from models.point_eval import PointConfusion
    from models.semkitti import list_frames, raw_to_train, read_labels, read_point_labels, read_scan

    pred_root = args.predictions or args.dataset
    try:
        frames = list_frames(args.dataset, args.split, args.sequences, require=["scan", "point_label"])
        frames = [f for f in frames if f.prediction_path(pred_root).exists()]
        if not frames:
            raise FileNotFoundError(
                f"no frame under {args.dataset} has a scan, point labels and a prediction "
                f"under {pred_root}/sequences/XX/predictions/"
            )
        conf = PointConfusion()
        for fr in frames:
            points = read_scan(fr.scan_path)
            semantic, _ = read_point_labels(fr.point_label_path, points.shape[0])
            pred = raw_to_train(
                read_labels(fr.prediction_path(pred_root)), strict=True, source=str(fr.prediction_path(pred_root))
            )
            conf.add(pred, points, semantic, args.z_convention)
    except (FormatError, FileNotFoundError, ValueError) as err:  # missing or malformed input files
        raise UsageError(str(err)) from None
    report = conf.scores()
    for name, v in report["per_class"].items():
        print(f"point IoU {name:>14} = " + ("absent" if v is None else f"{v:.2f}"))
    print(
        f"point mIoU (over the {len(report['present'])} classes present) = {report['miou']:.2f}  "
        f"[{report['scans']} scans, {report['points_scored']} points scored, {report['points_ignored']} ignored, "
        f"{report['points_outside']} outside the grid]"
    )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.points:
        return run_points(args)
    try:
        tiers = load_sc_tiers(args.sc_tiers) if args.sc_tiers is not None else None
        scores = evaluate_predictions(
            args.dataset,
            args.predictions,
            split=args.split,
            sequences=args.sequences,
            sc_tiers=tiers,
            progress=not args.no_progress,
        )
    except (MissingFilesError, FormatError, FileNotFoundError, ValueError) as err:  # missing or malformed input files
        raise UsageError(str(err)) from None
    print(RESULTS_BANNER)
    print("\n".join(scores.official_lines()))
    path = scores.write_scores_txt(args.output)
    logger.info("wrote %s", path)
    report = scores.to_dict()
    logger.info(
        "VRU-IoU = %.2f  SC-mIoU = %.2f (project tiers%s)  frames = %d",
        report["vru_iou"],
        report["sc_miou"] if report["sc_miou"] is not None else float("nan"),
        "" if args.sc_tiers is None else f" from {args.sc_tiers}",
        report["frames"],
    )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        logger.info("wrote %s", args.json)
    return 0
