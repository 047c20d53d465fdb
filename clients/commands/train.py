"""``gssc train base|refiner|sgsc --config FILE``: train a model from a YAML config.

Multi-process: ``torchrun --nproc_per_node N -m clients.cli train ...`` (gloo on CPU, NCCL on GPU).
A run resumes from ``<output.dir>/state.pt`` unless ``--fresh`` is given."""

from __future__ import annotations

import argparse
import logging

import yaml

from clients.errors import UsageError

log = logging.getLogger(__name__)


def _parse_override(text: str) -> tuple[str, object]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--set expects KEY=VALUE (e.g. optim.steps=100), got {text!r}")
    key, value = text.split("=", 1)
    return key.strip(), yaml.safe_load(value)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a base, an S2D2 refiner or SGSC from a YAML config")
    p.add_argument("task", choices=("base", "refiner", "sgsc"), help="what to train")
    p.add_argument("--config", required=True, help="training config (see models/configs/train/)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        type=_parse_override,
        default=[],
        metavar="KEY=VALUE",
        help="override a config value (dotted key), repeatable",
    )
    p.add_argument("--fresh", action="store_true", help="ignore an existing state.pt and start at step 0")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--export-only", action="store_true", help="do not train: export the model saved in <output.dir>/state.pt"
    )
    p.set_defaults(func=run)

    c = subparsers.add_parser("plot-run", help="plot a training run's loss curves (metrics.jsonl) as a PNG")
    c.add_argument("metrics", help="<output.dir>/metrics.jsonl of a run")
    c.add_argument("--png", required=True, help="write the plot here")
    c.add_argument("--title", default=None, help="plot title (default: the run directory and its length)")
    c.set_defaults(func=run_plot)


def run_plot(args) -> int:
    from models.training.curves import plot_curves

    print(f"wrote {plot_curves(args.metrics, args.png, title=args.title)}")
    return 0


def run(args) -> int:
    from models.training.config import load_config
    from models.training.trainer import Trainer

    try:
        cfg = load_config(args.config, dict(args.overrides))
    except (FileNotFoundError, ValueError) as exc:  # no such config, or one that does not validate
        raise UsageError(str(exc)) from None
    if cfg.task != args.task:
        raise UsageError(f"{args.config} is a {cfg.task!r} config, not {args.task!r}")
    log.info(
        "training %s %s for %d steps (global batch %d) -> %s",
        cfg.task,
        cfg.name,
        cfg.optim.steps,
        cfg.optim.batch_size,
        cfg.output.dir,
    )
    trainer = Trainer(cfg, resume=not args.fresh, show_progress=not args.no_progress)
    if args.export_only:
        from models.training.export import export_trained

        if trainer.step == 0:
            raise UsageError(f"--export-only: no trained state under {cfg.output.dir}")
        export_dir = cfg.output.export_dir or f"{cfg.output.dir}/export"
        export = export_trained(trainer, export_dir, completed=trainer.step >= cfg.optim.steps)
    else:
        export = trainer.fit()
    if export is not None:
        print(f"exported {cfg.name} -> {export}")
    return 0
