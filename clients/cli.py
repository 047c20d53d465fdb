"""The `gssc` command line: a thin dispatcher over `clients.commands.<name>` modules.

Exit codes, the same for every sub-command:

- 0: the job succeeded;
- 1: the job ran and failed (a check or gate that did not pass, frames that kept failing);
- 2: bad usage or bad input (an unknown flag or a flag value out of range, a missing or malformed input
  file, a model of the wrong kind, an unloadable checkpoint). The sub-command raises
  :class:`clients.errors.UsageError` (or a load fails with ``CheckpointError``) and ``main`` prints one
  line ``gssc <command>: <message>`` on stderr, no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# Explicit, ordered list of sub-command modules (no import-everything discovery).
# Each module defines add_parser(subparsers) and registers a `func` default on its parser.
COMMAND_MODULES: tuple[str, ...] = (
    "synth",
    "refine",
    "export",
    "bench",
    "render",
    "eval",
    "dwiou",
    "serve",
    "train",
    "profile",
    "gate_base",
    "dump_base",
    "heldout",
    "baselines",
    "real",
    "describe",
    "import_official",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gssc",
        description="gssc-serve: LiDAR semantic scene completion with the S2D2 refiner.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        module = importlib.import_module(f"clients.commands.{name}")
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from clients.errors import UsageError
    from models.bases.interface import CheckpointError

    try:
        code = args.func(args)
    except (UsageError, CheckpointError) as exc:  # bad input, or any load failure of any model: one line, exit 2
        print(f"gssc {args.command}: {exc}", file=sys.stderr)
        return 2
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
