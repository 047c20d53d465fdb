"""``gssc profile``: one refiner step per execution path, side by side in one process.

``gssc profile --model NAME --grid XxYxZ [--json FILE] [--paths a,b,...] [--weights DIR] [--repeats N]``

Runs the float32 eager reference and each candidate path on the same inputs, interleaved round by round
(the shared machine's speed drifts, so every path sees the same drift; the first path of a round rotates),
and prints per path the median ``seconds``, the ``paired_speedup`` over the reference (the median of the
per-round ratios reference / path, with their spread; ``speedup`` = reference median / path median is kept
in the JSON), the reference's own first call, timed before any other path was built, and a warning when its
timed rounds drift more than 20 % from it (``reference_drift``), the peak RSS growth
during its calls, the achieved GFLOP/s (the dense network's nominal FLOPs / seconds, so a path that does
less arithmetic shows its effective rate) and that rate's fraction of the measured machine peak of the
path's compute dtype (a large matmul and a large Conv3d, measured in the same run), plus its label
agreement with the reference. ``--json`` writes the same figures as ``{"default": NAME, "paths":
[{"name", "seconds", "speedup", "peak_rss_mb", "gflops", ...}], ...}``; ``default`` names the path
:func:`models.backends.paths.select_default_path` picks for this model on this device.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

from clients.errors import UsageError
from models.profiling import (
    format_table,
    grid_divisor_of,
    parse_grid,
    run_fidelity_gate,
    run_profile,
)

log = logging.getLogger(__name__)


def _main(args) -> int:
    try:
        grid = parse_grid(args.grid)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    paths = [p.strip() for p in args.paths.split(",") if p.strip()] if args.paths else None
    if paths:
        from models.backends.paths import EXECUTION_PATHS

        unknown = [p for p in paths if p not in EXECUTION_PATHS]
        if unknown:
            raise UsageError(
                f"unknown execution path(s) {', '.join(unknown)}; known: {', '.join(EXECUTION_PATHS.names())}"
            )
    if args.repeats < 1:
        raise UsageError("--repeats must be >= 1")
    if args.widen_from and (args.weights or args.stand_in_steps):
        raise UsageError("--widen-from builds the weights itself; drop --weights / --stand-in-steps")
    try:
        divisor = grid_divisor_of(args.model, args.weights)
    except Exception as exc:  # unknown config name, unreadable card
        raise UsageError(str(exc)) from None
    if any(g % divisor for g in grid):
        raise UsageError(
            f"--grid {args.grid}: every axis must be divisible by {divisor} for this refiner "
            f"(one factor 2 per down-sampling level), e.g. 64x64x16 or 256x256x32"
        )
    if args.gate:
        data = run_fidelity_gate(args.model, grid, paths, args.weights, args.stand_in_steps, args.widen_from)
        print(f"fidelity gate for {data['model']} ({data['weights']}) at {'x'.join(map(str, grid))}:")
        for name, r in sorted(data["paths"].items()):
            figures = (
                f"agreement {100 * r['agreement']:.3f} %, d mIoU {r['miou_delta_pp']:+.3f} pp"
                if r.get("agreement") is not None
                else r.get("error")
            )
            print(f"  {name:<20} {'PASS' if r['passed'] else 'FAIL'}  {figures}")
        return 0
    result = run_profile(args.model, grid, paths, args.weights, args.repeats, not args.no_peaks, args.widen_from)
    result["command"] = "gssc profile " + " ".join(args.argv_echo)
    print(format_table(result))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
        log.info("wrote %s", args.json)
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "profile", help="time one refiner step per execution path, side by side", description=__doc__.split("\n\n")[0]
    )
    p.add_argument(
        "--model",
        default="s2d2-small",
        help="refiner config (s2d2-full, s2d2-small, s2d2-tiny) or, with --weights, the name recorded in the results",
    )
    p.add_argument("--grid", default="64x64x16", help="XxYxZ, each divisible by 16 (default 64x64x16)")
    p.add_argument(
        "--paths",
        default=None,
        help="comma-separated execution paths (default: every available "
        "one for the CPU); the eager reference always runs",
    )
    p.add_argument("--weights", default=None, help="checkpoint directory (config.json + safetensors)")
    p.add_argument(
        "--widen-from",
        default=None,
        metavar="DIR",
        help="a trained refiner checkpoint (e.g. models/legacy/s2d2-tiny-ps3-demo) widened to --model's "
        "config, function-preserving: the full-size cost with trained logits (for configs without "
        "trained weights)",
    )
    p.add_argument("--repeats", type=int, default=3, help="timed rounds; the median is reported (default 3)")
    p.add_argument("--json", default=None, help="write the figures to this file")
    p.add_argument("--no-peaks", action="store_true", help="skip measuring the machine's matmul/Conv3d peaks")
    p.add_argument(
        "--gate",
        action="store_true",
        help="run the fidelity gate on the held-out scenes instead "
        "and store its results (models/configs/fidelity/<model>.json) for the default selection",
    )
    p.add_argument(
        "--stand-in-steps",
        type=int,
        default=0,
        help="with --gate: gate a copy-trained stand-in "
        "trained for this many steps (for configs without trained weights)",
    )

    def run(args):
        args.argv_echo = [a for a in sys.argv[2:]] if len(sys.argv) > 2 else []
        return _main(args)

    p.set_defaults(func=run)
