"""`gssc export triton`: a Triton model repository (ONNX refiner step + config.pbtxt, dynamic batching)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from clients.errors import UsageError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("export", help="export models for other servers (Triton)")
    sub = p.add_subparsers(dest="target", metavar="TARGET")
    t = sub.add_parser(
        "triton",
        help="write a Triton model repository for the refiner",
        description="Exports one denoiser step to ONNX at the model card's grid and writes "
        "REPO/<name>/config.pbtxt (onnxruntime backend, dynamic batching) naming the graph's "
        "real inputs and outputs.",
    )
    t.add_argument("--model", required=True, type=Path, help="refiner checkpoint directory (config.json + safetensors)")
    t.add_argument("--out", required=True, type=Path, help="Triton model repository to write into")
    t.add_argument("--name", default=None, help="model name in the repository (default: the card's name)")
    t.add_argument("--max-batch-size", type=int, default=4, help="Triton max_batch_size (default 4)")
    t.add_argument("--max-queue-delay-us", type=int, default=5000, help="dynamic batching queue delay (default 5000)")
    t.add_argument("--gpu", action="store_true", help="instance_group KIND_GPU instead of KIND_CPU")
    t.set_defaults(func=run_triton)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_triton(args: argparse.Namespace) -> int:
    from clients.triton import export_triton_repository

    if args.max_batch_size < 1:
        raise UsageError("--max-batch-size must be >= 1")
    try:
        folder = export_triton_repository(
            args.model,
            args.out,
            name=args.name,
            max_batch_size=args.max_batch_size,
            kind="KIND_GPU" if args.gpu else "KIND_CPU",
            max_queue_delay_us=args.max_queue_delay_us,
        )
    except (ValueError, FileNotFoundError) as exc:
        raise UsageError(str(exc)) from None
    print(
        json.dumps(
            {"model": str(folder), "onnx": str(folder / "1" / "model.onnx"), "config": str(folder / "config.pbtxt")}
        )
    )
    return 0
