"""`gssc refine`: refine a folder of base predictions into S²D²-refined predictions (and a zip)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from clients.errors import UsageError
from models.tta import TTA_MODES

log = logging.getLogger(__name__)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "refine",
        help="refine a folder of base predictions (resumable; optional leaderboard zip; local, server or Ray)",
        description="Refine every frame's base prediction with the S2D2 refiner and write "
        "OUTPUT/sequences/XX/predictions/NNNNNN.label (uint16 raw ids), atomically and resumably.",
    )
    p.add_argument("--dataset", required=True, type=Path, help="SemanticKITTI root (sequences/XX/voxels/*.bin)")
    p.add_argument(
        "--base-predictions",
        required=True,
        type=Path,
        help="root of the base's predictions (sequences/XX/predictions/NNNNNN.label, uint16 raw ids)",
    )
    p.add_argument("--output", required=True, type=Path, help="root the refined predictions are written under")
    p.add_argument(
        "--split", default="valid", choices=("train", "valid", "test"), help="split to refine (default valid)"
    )
    p.add_argument("--sequences", nargs="+", default=None, help="only these sequences (e.g. 11 12)")
    p.add_argument(
        "--base-layout",
        default=None,
        choices=("semantickitti", "refiner"),
        help="layout of --base-predictions when the root holds both (as `gssc dump-base` writes): "
        "sequences/XX/predictions/NNNNNN.label (semantickitti) or XX/NNNNNN_pred.npy (refiner); "
        "default: detected",
    )
    p.add_argument(
        "--model",
        default=None,
        help="refiner: a checkpoint directory or a name in --model-repo (default: deployment.json's refiner)",
    )
    p.add_argument("--model-repo", type=Path, default=None, help="model repository (default: the bundled models/zoo)")
    p.add_argument("--steps", type=int, default=1, help="correction steps N (default 1)")
    p.add_argument("--tta", default="none", choices=TTA_MODES, help="test-time augmentation (default none)")
    p.add_argument(
        "--bev",
        default="base",
        choices=("base", "zero"),
        help="the refiner's BEV condition: base = derived from the base prediction (default, the documented "
        "rule), zero = all zeros, as the official no-TTA script scripts/infer.py conditions (docs/bases.md)",
    )
    p.add_argument("--device", default="cpu", help="torch device for in-process refinement (default cpu)")
    p.add_argument(
        "--execution-path",
        default=None,
        help="refiner execution path (gssc profile lists them) or auto = the fastest path the "
        "refiner's stored fidelity gate allows; default: $GSSC_EXECUTION_PATH, else auto",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads (per Ray actor with --ray, default 1; else torch's default). "
        "Byte-identical outputs across runs need the same value",
    )
    p.add_argument("--server", default=None, help="refine through a running gssc server at this URL instead")
    p.add_argument("--token", default=None, help="bearer token for --server")
    p.add_argument("--workers", type=int, default=1, help="frames in flight (threads, or Ray actors with --ray)")
    p.add_argument("--resume", action="store_true", help="skip frames already written and verified")
    p.add_argument(
        "--retries", type=int, default=2, help="retries of a failing frame before it is reported (default 2)"
    )
    p.add_argument("--zip", dest="zip_path", type=Path, default=None, help="also write a leaderboard submission zip")
    p.add_argument("--description", default=None, help="text of the zip's optional description.txt")
    p.add_argument(
        "--ray",
        nargs="?",
        const="local",
        default=None,
        metavar="ADDRESS",
        help="run on Ray Data: no value = a local Ray instance, 'auto' or ray://host:port = a cluster",
    )
    p.add_argument("--ray-cpus", type=int, default=None, help="CPUs of a local Ray instance (default: all)")
    p.add_argument("--report", type=Path, default=None, help="write the run's report as JSON here")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from clients.refine import LocalRefiner, RefineError, RefineJob, RemoteRefiner, resolve_model_dir, run_refine
    from models.semkitti import FormatError, MissingFilesError

    job = RefineJob(
        dataset=args.dataset,
        base_predictions=args.base_predictions,
        output=args.output,
        split=args.split,
        sequences=args.sequences,
        steps=args.steps,
        tta=args.tta,
        workers=args.workers,
        resume=args.resume,
        zip_path=args.zip_path,
        retries=args.retries,
        description=args.description,
        base_layout=args.base_layout,
    )
    log.info("refine: %s", {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "func"})
    try:
        job.frames()  # every missing input listed before any model is loaded
        if args.bev != "base" and (args.ray is not None or args.server):
            raise RefineError(
                "--bev zero applies to in-process refinement (with a server, pass bev=zero to "
                "/v1/complete or the inference protocol yourself)"
            )
        if args.ray is not None:
            if args.server:
                raise RefineError("--ray and --server exclude each other (the Ray actors load the model themselves)")
            from clients.ray_refine import run_refine_ray

            model_dir = resolve_model_dir(args.model, args.model_repo)
            report = run_refine_ray(
                job,
                model_dir,
                address=args.ray,
                num_cpus=args.ray_cpus,
                device=args.device,
                threads=args.threads,
                execution_path=args.execution_path,
            )
        else:
            if args.server:
                if args.execution_path:
                    raise RefineError(
                        "--execution-path applies to in-process refinement; with --server the "
                        "server's own setting (GSSC_EXECUTION_PATH) decides"
                    )
                refiner = RemoteRefiner(args.server, model=args.model, token=args.token)
            else:
                refiner = LocalRefiner(
                    resolve_model_dir(args.model, args.model_repo),
                    device=args.device,
                    threads=args.threads,
                    execution_path=args.execution_path,
                    bev=args.bev,
                )
            report = run_refine(job, refiner)
    except (RefineError, MissingFilesError, FormatError, FileNotFoundError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    summary = report.to_dict()
    if args.report:
        args.report.write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: summary[k] for k in ("total", "refined", "resumed", "seconds", "zip_path", "ok")}))
    if report.failed:
        print(
            f"gssc refine: {len(report.failed)} frame(s) FAILED after {args.retries + 1} attempts each:",
            file=sys.stderr,
        )
        for key, err in sorted(report.failed.items()):
            print(f"  {key}: {err}", file=sys.stderr)
        return 1
    return 0
