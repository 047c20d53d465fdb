"""`gssc import official SRC --out REPO/NAME`: an official checkpoint as it ships (a GSSC-S2D2 run
directory or ``model_ema.safetensors``, the v1.0.0 ``.pt``, an LMSCNet / SCPNet / JS3C-Net checkpoint)
written as a project checkpoint whose model card records the source files' sha256 and provenance."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "import",
        help="import an official checkpoint (S2D2 refiner or LMSCNet/SCPNet/JS3C-Net base) into a model repository",
        description="`gssc import official SRC --out REPO/NAME`: loads SRC strictly (the layout is detected: run "
        "directory with model_ema.safetensors and optionally the trainer's config.json, v1.0.0 .pt, LMSCNet torch "
        "dict, SCPNet or JS3C-Net state dict) and writes REPO/NAME/config.json + model.safetensors; the card's "
        "provenance records the source's format and the sha256 of every file read.",
    )
    p.add_argument("origin", choices=("official",), help="where SRC comes from (the official releases)")
    p.add_argument("source", type=Path, metavar="SRC", help="official run directory or checkpoint file")
    p.add_argument("--out", required=True, type=Path, metavar="REPO/NAME", help="new model folder to write")
    p.add_argument("--name", default=None, help="model name in the card (default: the folder name)")
    p.add_argument(
        "--live",
        action="store_true",
        help="the live weights instead of the EMA ones (v1.0.0 .pt, "
        "or model.safetensors in a run directory holding both)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from models.checkpoints import import_official_to_repository

    card = import_official_to_repository(args.source, args.out, name=args.name, use_ema=not args.live)
    print(
        json.dumps(
            {
                "model": str(args.out),
                "name": card.name,
                "kind": card.kind,
                "architecture": card.architecture,
                "parameters": card.parameter_count,
                "provenance": card.provenance,
            },
            indent=2,
        )
    )
    return 0
