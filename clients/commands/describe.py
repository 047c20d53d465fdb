"""`gssc describe NAME [--json] [--grid XxYxZ] [--weights DIR]`: the architecture summary of a refiner
configuration ("s2d2-full", "s2d2-small", ...) or of any architecture registered in
``models.registry.ARCHITECTURES`` (built with its default config ``{}``; its kind: refiner, base or
architecture): parameters, state tensors, parameters per top-level module, FLOPs at a grid, and the
model card (hashes verified) of a checkpoint: ``--weights DIR``, or NAME a model directory or a model
of the bundled ``models/zoo``.

FLOPs are 2 x multiply-accumulates of every Conv/ConvTranspose/Linear, counted by forward hooks. For
the refiner the dense network is counted at a small grid with the same level structure and scaled by
the voxel ratio (exact: every level's size scales by the same factor); the sparse LiDAR encoder's cost
depends on the sweep: exact for ``--lidar BIN``, else estimated at ``--occupancy``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from clients.errors import UsageError
from models.describe import FULL_GRID, describe


def parse_grid(text: str) -> tuple[int, int, int]:
    """``--grid`` for argparse (its message shown as the usage error)."""
    from models.geometry import parse_grid as parse

    try:
        return parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "describe",
        help="architecture summary: parameters, state tensors, FLOPs, model card",
        description="Describe a refiner configuration or a registered architecture (built with its default config).",
    )
    p.add_argument(
        "name",
        nargs="?",
        default=None,
        help="refiner config (s2d2-full, s2d2-small, s2d2-tiny), architecture name, model directory or "
        "model of models/zoo (s2d2-small-ps3-v2); optional with --weights (the card names it)",
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument("--grid", type=parse_grid, default=FULL_GRID, help="grid for FLOPs (default 256x256x32)")
    p.add_argument(
        "--weights",
        type=Path,
        default=None,
        metavar="DIR",
        help="checkpoint directory: show its model card (sha256 verified) and describe its config",
    )
    p.add_argument(
        "--occupancy",
        type=float,
        default=0.01,
        help="fraction of active LiDAR voxels per level for the sparse-encoder estimate (default 0.01)",
    )
    p.add_argument(
        "--lidar",
        type=Path,
        default=None,
        metavar="BIN",
        help="a SemanticKITTI voxels/*.bin sweep (256x256x32): count the sparse encoder's sites exactly",
    )
    p.add_argument("--no-flops", action="store_true", help="skip the FLOP count")
    p.set_defaults(func=run)


def format_text(report: dict) -> str:
    lines = [
        f"{report['name']}  ({report['kind']}, architecture {report['architecture']})",
        f"  parameters         {report['parameters']:,}  (trainable {report['trainable_parameters']:,})",
        f"  state tensors      {report['state_tensors']}  ({report['parameter_tensors']} parameters + "
        f"{report['buffer_tensors']} buffers)",
    ]
    f = report.get("flops_at_grid")
    if f:
        grid = "x".join(map(str, f["grid"]))
        lines.append(
            f"  FLOPs at {grid:<10} "
            + (f"{f['flops'] / 1e12:.3f} TFLOP" if f.get("flops") is not None else f"not counted ({f.get('error')})")
        )
        if f.get("sparse_encoder_flops") is not None:
            lines.append(
                f"    dense {f['dense_flops'] / 1e12:.3f} TFLOP + sparse LiDAR encoder "
                f"{f['sparse_encoder_flops'] / 1e9:.2f} GFLOP ({f['sparse_sites_source']}; sites per "
                f"level {f['sparse_encoder_active_sites']})"
            )
    lines.append("  parameters per module:")
    for k, v in report["per_module"].items():
        lines.append(f"    {k:<16} {v:>12,}")
    if "model_card" in report:
        card = report["model_card"]
        lines.append(f"  model card: {card['name']} ({card['kind']}), grid {card['grid']}, files verified")
        for fname, digest in card["files"].items():
            lines.append(f"    {fname}  sha256 {digest}")
        if card.get("metrics"):
            lines.append(f"    metrics: {json.dumps(card['metrics'])}")
        if card.get("notes"):
            lines.append(f"    notes: {card['notes']}")
    return "\n".join(lines)


def run(args) -> int:
    try:
        report = describe(
            args.name, args.grid, args.weights, args.occupancy, flops=not args.no_flops, lidar_path=args.lidar
        )
    except (ValueError, KeyError) as exc:
        raise UsageError(str(exc)) from None
    print(json.dumps(report, indent=2) if args.json else format_text(report))
    return 0
