"""`gssc real-targets` (a training root from the real sample: each labelled scan's sweep and its accumulated
target) and `gssc real-check` (the accumulated grids' occlusion from the frame's own position against the
official ``.occluded``, per sequence). The work is in models.realdata."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from clients.errors import UsageError


def add_parser(subparsers) -> None:
    t = subparsers.add_parser(
        "real-targets",
        help="write a training root from the real sample: every labelled scan's sweep and accumulated target",
        description="For every labelled scan of the split: voxels/NNNNNN.bin (its own sweep), .label (its target "
        "accumulated from every labelled scan of its sequence, SemanticKITTI's recipe) and .invalid (what "
        "training ignores: outside the known region). Frames already written are kept (it resumes).",
    )
    t.add_argument("--split", choices=("train", "val", "heldout"), required=True)
    t.add_argument("--sample", type=Path, default=None, help="the real sample root (default ../shared/...)")
    t.add_argument("--out", type=Path, required=True, help="output root (SemanticKITTI layout)")
    t.add_argument("--z-convention", choices=("v1.0", "v1.1"), default="v1.1")
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(func=run_targets)

    c = subparsers.add_parser(
        "real-check",
        help="occlusion of the accumulated grids from the frame's own position against the official .occluded",
        description="For frames 000000 and 000005 of each sequence (v1.0 convention, as the official files): the "
        "accumulated target's occlusion from the frame's own sensor position compared with the official "
        ".occluded (which comes from 70 scans, so the agreement is not exact), and the sweep against the .bin.",
    )
    c.add_argument("--sequences", default=None, help="comma-separated (default: every sequence of the sample)")
    c.add_argument("--sample", type=Path, default=None)
    c.add_argument("--json", type=Path, default=None)
    c.set_defaults(func=run_check)


def _sample(args) -> Path:
    from models.realdata import SAMPLE_ROOT

    root = args.sample or SAMPLE_ROOT
    if not (root / "velo_to_cam.tsv").is_file():
        raise UsageError(f"real sample not found: {root} (pass --sample)")
    return root


def run_targets(args: argparse.Namespace) -> int:
    from models.realdata import open_sequences, write_training_root

    keys = write_training_root(
        open_sequences(args.split, _sample(args)), args.out, version=args.z_convention, progress=not args.no_progress
    )
    print(f"{len(keys)} scans under {args.out}")
    return 0


def run_check(args: argparse.Namespace) -> int:
    from models.realdata import SPLITS, TARGET_FRAMES, occlusion_agreement, open_sequences

    names = args.sequences.split(",") if args.sequences else sorted({s for v in SPLITS.values() for s in v})
    try:
        sequences = open_sequences([n.strip() for n in names], _sample(args))
    except (ValueError, FileNotFoundError) as exc:
        raise UsageError(str(exc)) from None
    rows = []
    for seq in sequences:
        for fid in TARGET_FRAMES:
            if seq.official(fid, "v1.0") is None:
                continue
            row = occlusion_agreement(seq, fid)
            rows.append(row)
            print(
                f"{row['key']}: occluded agreement {row['agreement']:.3f} (ours visible {row['visible']:.3f}, "
                f"official {row['official_visible']:.3f}; of the official visible, ours visible "
                f"{row['official_visible_recall']:.3f}); sweep vs .bin: {row['sweep_extra']} extra, "
                f"{row['sweep_missing']} missing"
            )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"frames": rows}, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
