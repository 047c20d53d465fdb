"""``gssc gate-base --weights DIR``: gate a base's fast execution paths (:mod:`models.bases.gate`).

Loads the base (a project model directory or an official checkpoint, sha256 verified), runs every
path that applies to it (or ``--paths``) beside the float32 ``eager`` reference on the real labelled
sweeps of sequence 08 and ``--synthetic`` scenes of the validation seed 3000, interleaved, and writes
the record to ``DIR/gate.json`` (``--out`` elsewhere) bound to the weights' sha256. The service's
``auto`` then runs the base on the fastest path that passed. Exit 0 when the record was written
(whatever passed), 2 on a bad argument or an unloadable base.
"""

from __future__ import annotations

import logging
import shlex
import sys
from pathlib import Path

from clients.errors import UsageError

logger = logging.getLogger(__name__)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "gate-base",
        help="gate a base's fast execution paths against float32 eager",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--weights", type=Path, required=True, help="the base's model directory or checkpoint file")
    p.add_argument("--paths", default=None, help="comma-separated paths (default: every path that applies)")
    p.add_argument("--synthetic", type=int, default=4, help="synthetic validation scenes (seed 3000; default 4)")
    p.add_argument(
        "--real-root", type=Path, default=None, help="SemanticKITTI mini root (default ../shared/data/real/...)"
    )
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument(
        "--out", type=Path, default=None, help="write the record here (default: the model directory's gate.json)"
    )
    p.set_defaults(func=run)


def run(args) -> int:
    import json

    import torch

    from models.bases.gate import GATE_FILE, gate_scenes, run_base_gate, save_base_gate, weights_sha256_of
    from models.bases.paths import paths_for
    from models.checkpoints import load_checkpoint

    if args.threads:
        torch.set_num_threads(args.threads)
    module, card = load_checkpoint(args.weights)
    if card.kind != "base":
        raise UsageError(f"{args.weights} holds a {card.kind}, not a base")
    if getattr(module, "needs_scan", False):
        raise UsageError(f"{card.name} works on raw scans; the base gate covers occupancy bases only")
    applicable = paths_for(module)
    paths = applicable if args.paths is None else [p.strip() for p in args.paths.split(",") if p.strip()]
    unknown = [p for p in paths if p not in applicable]
    if unknown:
        raise UsageError(
            f"paths {unknown} are unknown or do not apply to {card.name}; known here: {', '.join(applicable)}"
        )
    scenes = gate_scenes(args.real_root, synthetic=args.synthetic, grid=tuple(card.grid))
    logger.info("gate-base %s: paths %s on %d scenes", card.name, paths, len(scenes))
    results = run_base_gate(module, paths, scenes)
    directory = args.weights if args.weights.is_dir() else args.weights.parent
    command = "gssc " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if "gate-base" in sys.argv[1:3] else ""
    out = save_base_gate(
        args.out or directory / GATE_FILE, card.name, weights_sha256_of(card), results, scenes, command=command
    )
    print(f"{'path':16s} {'passed':>6s} {'agreement':>10s} {'dmIoU pp':>9s} {'median s':>9s}")
    for name, r in results.items():
        if r.error:
            print(f"{name:16s} {'no':>6s}  error: {r.error}")
        else:
            print(
                f"{name:16s} {'yes' if r.passed else 'no':>6s} {100 * r.agreement:9.4f}% {r.miou_delta_pp:+9.4f} "
                f"{r.seconds:9.3f}"
            )
    print(json.dumps({"gate": str(out), "passed": [n for n, r in results.items() if r.passed]}))
    return 0
