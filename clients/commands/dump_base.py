"""``gssc dump-base``: run a frozen base over a SemanticKITTI root and write its predictions in both
layouts the precomputed base reads:

- ``<out>/sequences/SS/predictions/NNNNNN.label``: uint16 RAW ids (what ``gssc eval`` scores),
- ``<out>/SS/NNNNNN_pred.npy``: uint8 train ids ``[256, 256, 32]`` (what refiner training reads).

Frames whose two files already exist are skipped, so an interrupted dump resumes."""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

from clients.errors import UsageError

log = logging.getLogger("gssc.dump_base")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "dump-base", help="write a base's predictions over a dataset (raw .label + train-id .npy)"
    )
    p.add_argument(
        "--model", default=None, help="base model directory (config.json + safetensors); default: the deployment's base"
    )
    p.add_argument("--root", required=True, type=Path, help="SemanticKITTI root with voxels/*.bin")
    p.add_argument("--split", default="train", help="train | valid | test (ignored with --sequences)")
    p.add_argument("--sequences", default=None, help="comma-separated sequence ids, e.g. 00,01")
    p.add_argument("--first", type=int, default=0, help="first frame (of the sorted frames) to dump")
    p.add_argument("--limit", type=int, default=None, help="dump at most this many frames")
    p.add_argument("--out", required=True, type=Path, help="output root for the predictions")
    p.add_argument("--no-ema", action="store_true", help="use the live weights instead of the EMA weights")
    p.add_argument("--overwrite", action="store_true", help="recompute frames that already exist")
    p.set_defaults(func=run)


def atomic_save(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch
    from tqdm import tqdm

    from models.checkpoints import load_checkpoint
    from models.deployment import deployment_model_dir
    from models.semkitti import MissingFilesError, list_frames, read_bits, train_to_raw, write_labels
    from models.training.datasets import base_prediction_paths

    if args.first < 0 or (args.limit is not None and args.limit < 1):
        raise UsageError("--first must be >= 0 and --limit >= 1")
    sequences = [s.strip() for s in args.sequences.split(",")] if args.sequences else None
    try:
        frames = list_frames(args.root, args.split, sequences, require=("occupancy",))
    except (MissingFilesError, ValueError) as exc:  # a missing root or sequence, an unknown split
        raise UsageError(str(exc)) from None
    frames = frames[args.first : None if args.limit is None else args.first + args.limit]
    if not frames:
        raise UsageError(f"no frames to dump under {args.root}")
    model_dir = Path(args.model) if args.model else deployment_model_dir("base")
    base, card = load_checkpoint(model_dir, use_ema=not args.no_ema)
    if card.kind != "base":
        raise UsageError(f"{model_dir} holds a {card.kind!r} model, not a base")
    log.info("dump-base: %s (%s) over %d frames of %s -> %s", card.name, model_dir, len(frames), args.root, args.out)
    done = 0
    for frame in tqdm(frames, desc="dump-base", unit="frame"):
        label_path, npy_path = base_prediction_paths(args.out, frame)
        if not args.overwrite and label_path.exists() and npy_path.exists():
            continue
        occupancy = torch.from_numpy(read_bits(frame.occupancy_path)).float()[None, None]
        with torch.inference_mode():
            pred = base(occupancy).argmax(dim=1)[0].to(torch.uint8).numpy()
        atomic_save(npy_path, lambda p, pred=pred: np.save(open(p, "wb"), pred, allow_pickle=False))
        atomic_save(label_path, lambda p, pred=pred: write_labels(p, train_to_raw(pred)))
        done += 1
    print(f"dump-base: wrote {done} frames ({len(frames) - done} already present) to {args.out}")
    return 0
