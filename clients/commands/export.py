"""`gssc export triton`: a Triton model repository, either the whole pipeline as a Python-backend
model (``--pipeline``, :mod:`service.triton_pipeline`) or one ONNX refiner step for a Triton with the
onnxruntime backend (``--step``, the default as before, :mod:`clients.triton`)."""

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
        help="write a Triton model repository (the whole pipeline, or one ONNX refiner step)",
        description="--pipeline: the whole pipeline (base, BEV, N steps, D4 TTA, every output) as a "
        "Python-backend model with the inputs, outputs and request parameters of `gssc serve`; the "
        "models are copied into REPO/<name>/1/. --step (the default): one denoiser step exported to "
        "ONNX at the model card's grid and REPO/<name>/config.pbtxt for the onnxruntime backend (a GPU "
        "Triton), the caller keeping the sampling loop.",
    )
    mode = t.add_mutually_exclusive_group()
    mode.add_argument("--pipeline", action="store_true", help="the whole pipeline as a Python-backend model")
    mode.add_argument("--step", action="store_true", help="one ONNX refiner step, onnxruntime backend (default)")
    t.add_argument(
        "--model",
        default=None,
        help="refiner directory or zoo name (--step: required; --pipeline: default the deployment's)",
    )
    t.add_argument("--base", default=None, help="--pipeline: base directory or zoo name (default the deployment's)")
    t.add_argument("--out", required=True, type=Path, help="Triton model repository to write into")
    t.add_argument("--name", default=None, help="model name in the repository (default: the refiner card's name)")
    t.add_argument("--max-batch-size", type=int, default=4, help="Triton max_batch_size (default 4)")
    t.add_argument("--max-queue-delay-us", type=int, default=5000, help="dynamic batching queue delay (default 5000)")
    t.add_argument("--gpu", action="store_true", help="instance_group KIND_GPU instead of KIND_CPU")
    t.set_defaults(func=run_triton)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_triton(args: argparse.Namespace) -> int:
    if args.max_batch_size < 1:
        raise UsageError("--max-batch-size must be >= 1")
    batching = {
        "name": args.name,
        "max_batch_size": args.max_batch_size,
        "max_queue_delay_us": args.max_queue_delay_us,
        "kind": "KIND_GPU" if args.gpu else "KIND_CPU",
    }
    try:
        if args.pipeline:
            from service.triton_pipeline import export_pipeline_repository

            folder = export_pipeline_repository(args.out, model=args.model, base=args.base, **batching)
            written = {"python": str(folder / "1" / "model.py")}
        else:
            if args.base is not None:
                raise UsageError("--base belongs to --pipeline (the step export is the refiner alone)")
            if args.model is None:
                raise UsageError("--step needs --model (the refiner to export)")
            from clients.triton import export_triton_repository

            folder = export_triton_repository(Path(args.model), args.out, **batching)
            written = {"onnx": str(folder / "1" / "model.onnx")}
    except (ValueError, FileNotFoundError) as exc:
        raise UsageError(str(exc)) from None
    print(json.dumps({"model": str(folder), **written, "config": str(folder / "config.pbtxt")}))
    return 0
