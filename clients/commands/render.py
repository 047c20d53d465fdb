"""`gssc render`: BEV PNGs (sweep, base, refined, ground truth) in the SemanticKITTI palette."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from clients.errors import UsageError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "render",
        help="write BEV PNGs of a sweep, its base and refined predictions and the ground truth",
        description="Files may be named directly or picked by --frame from a dataset and prediction roots. "
        "With --server and no refined prediction, the sweep (and base) are sent to the server to refine.",
    )
    p.add_argument("--out", required=True, type=Path, help="folder for <panel>.png and panels.png")
    p.add_argument("--sweep", type=Path, help="packed occupancy voxels/NNNNNN.bin")
    p.add_argument("--base", type=Path, help="base prediction .label (uint16 raw ids)")
    p.add_argument("--refined", type=Path, help="refined prediction .label (uint16 raw ids)")
    p.add_argument("--ground-truth", type=Path, help="voxels/NNNNNN.label (uint16 raw ids)")
    p.add_argument("--dataset", type=Path, help="SemanticKITTI root: takes --sweep and --ground-truth from --frame")
    p.add_argument("--frame", help="frame key XX/NNNNNN for --dataset / --base-predictions / --predictions")
    p.add_argument("--base-predictions", type=Path, help="root of base predictions (sequences/XX/predictions)")
    p.add_argument("--predictions", type=Path, help="root of refined predictions (sequences/XX/predictions)")
    p.add_argument("--server", help="refine through this gssc server when no refined prediction is given")
    p.add_argument("--steps", type=int, default=None, help="refiner steps for --server")
    p.add_argument("--scale", type=int, default=2, help="pixels per voxel column (default 2)")
    p.set_defaults(func=run)


def _pick(args) -> dict[str, Path | None]:
    files = {"sweep": args.sweep, "base": args.base, "refined": args.refined, "ground_truth": args.ground_truth}
    if args.frame:
        from models.semkitti import Frame

        seq, _, fid = args.frame.partition("/")
        if not (seq.isdigit() and fid.isdigit()):
            raise ValueError(f"--frame must look like 08/000000, got {args.frame!r}")
        frame = Frame(args.dataset or Path("."), f"{int(seq):02d}", fid)
        if args.dataset:
            files["sweep"] = files["sweep"] or frame.occupancy_path
            if frame.label_path.is_file():
                files["ground_truth"] = files["ground_truth"] or frame.label_path
        if args.base_predictions:
            files["base"] = files["base"] or frame.prediction_path(args.base_predictions)
        if args.predictions:
            files["refined"] = files["refined"] or frame.prediction_path(args.predictions)
    return files


def run(args: argparse.Namespace) -> int:
    from clients.render import render_panels, write_panels
    from models.semkitti import FormatError, raw_to_train, read_bits, read_labels

    try:
        files = _pick(args)
        arrays = {}
        if files["sweep"]:
            arrays["sweep"] = read_bits(files["sweep"])
        for name in ("base", "refined", "ground_truth"):
            if files[name]:
                arrays[name] = raw_to_train(read_labels(files[name]), source=str(files[name]))
        if args.server and "refined" not in arrays:
            if "sweep" not in arrays:
                raise ValueError("--server needs a sweep to refine (--sweep or --dataset with --frame)")
            from clients.client import GSSCClient

            with GSSCClient(args.server) as client:
                result = client.complete(
                    occupancy=arrays["sweep"],
                    base_labels=arrays.get("base"),
                    steps=args.steps,
                    outputs=("labels", "base_labels"),
                )
            arrays["refined"] = result.labels
            arrays.setdefault("base", result.base_labels)
        written = write_panels(render_panels(scale=args.scale, **arrays), args.out)
    except (ValueError, FormatError, FileNotFoundError) as exc:
        raise UsageError(str(exc)) from None
    print(json.dumps({name: str(path) for name, path in written.items()}))
    return 0
