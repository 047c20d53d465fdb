"""`gssc dwiou`: deployment-weighted VRU IoU, DW-IoU_c = 1 - (1 - IoU_c)^(R * T_w)
(docs/method.md, "Metrics (DW-IoU)")."""

from __future__ import annotations

import argparse
import json

from clients.errors import UsageError
from models.metrics import dw_iou, dw_vru_iou
from models.semkitti import CLASS_NAMES, VRU_CLASSES

DEFAULT_WINDOWS = (0.5, 1.0, 2.0, 2.5)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "dwiou",
        help="deployment-weighted IoU of the VRU classes at a deployed frame rate",
        description=(
            "DW-IoU_c = 1 - (1 - IoU_c)^(R * T_w) per VRU class and DW-VRU-IoU = their mean, for each "
            "reaction window T_w. R is the END-TO-END deployed rate. An optimistic upper bound (frames "
            "are correlated), not a detection probability."
        ),
    )
    p.add_argument(
        "--iou",
        nargs=3,
        type=float,
        required=True,
        metavar=("PERSON", "BICYCLIST", "MOTORCYCLIST"),
        help="per-class IoU in PERCENT (as the leaderboard prints them)",
    )
    p.add_argument("--rate", type=float, required=True, metavar="FPS", help="deployed end-to-end frames per second")
    p.add_argument(
        "--windows",
        nargs="+",
        type=float,
        default=list(DEFAULT_WINDOWS),
        metavar="SECONDS",
        help="reaction windows T_w in seconds (default: 0.5 1 2 2.5)",
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=run)


def compute(iou_percent: list[float], rate: float, windows: list[float]) -> dict:
    """The report: every IoU in percent. Raises ValueError on out-of-range input."""
    for v in iou_percent:
        if not 0.0 <= v <= 100.0:
            raise ValueError(f"IoU values are percent in [0, 100], got {v}")
    fractions = [v / 100.0 for v in iou_percent]
    names = [CLASS_NAMES[c] for c in VRU_CLASSES]
    rows = []
    for w in windows:
        per_class = dw_iou(fractions, rate, w)
        rows.append(
            {
                "window_s": w,
                "dw_iou": {n: float(x) * 100.0 for n, x in zip(names, per_class)},
                "dw_vru_iou": dw_vru_iou(fractions, rate, w) * 100.0,
            }
        )
    return {
        "rate_fps": rate,
        "iou": dict(zip(names, iou_percent)),
        "vru_iou": sum(iou_percent) / len(iou_percent),
        "windows": rows,
    }


def run(args: argparse.Namespace) -> int:
    try:
        report = compute(args.iou, args.rate, args.windows)
    except ValueError as err:
        raise UsageError(str(err)) from None
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    names = list(report["iou"])
    print(
        f"R = {args.rate:g} FPS end to end; IoU (%) "
        + ", ".join(f"{n} {v:.1f}" for n, v in report["iou"].items())
        + f"; VRU-IoU {report['vru_iou']:.1f}"
    )
    header = ["T_w [s]"] + [f"DW-IoU {n}" for n in names] + ["DW-VRU-IoU"]
    widths = [len(h) for h in header]
    print("  ".join(header))
    for row in report["windows"]:
        cells = [f"{row['window_s']:g}"] + [f"{row['dw_iou'][n]:.1f}" for n in names] + [f"{row['dw_vru_iou']:.1f}"]
        print("  ".join(f"{c:>{w}}" for c, w in zip(cells, widths)))
    return 0
