"""Score a base's predictions, the trivial rules and (optionally) a refiner on the validation root.

Every choice of the training recipes is made on validation seed 3000 (``data/ps3_v2_val``, made by
``gssc synth-pools``), never on the held-out seed. This scores, with the official semantics (one global
confusion matrix, each frame's ``.invalid``), on the first ``--scenes`` validation frames:

- ``base``: the predictions under ``--base-predictions`` (a ``gssc dump-base`` output);
- ``trivial_height_bands`` / ``trivial_all_road``: the trivial rules of ``gssc heldout``;
- with ``--refiner DIR``: ``refined_n1`` (N = 1 on the base's predictions) and ``refined_n1_empty_base``.

    OMP_NUM_THREADS=2 .venv/bin/python deploy/training/score_validation.py \
        --base-predictions runs/base_v2/val_predictions_live --refiner runs/refiner_v2/export \
        --scenes 16 --json docs/training/refiner_v2/val_16.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def main(argv=None) -> int:
    import torch
    from tqdm import tqdm

    from models.baselines import DEFAULT_BANDS, HeightBandRule, ablation_prediction, trivial_predictions
    from models.metrics import SSCConfusion, SSCScores
    from models.semkitti import list_frames, read_bits, read_labels, train_to_raw
    from models.training.datasets import read_base_prediction

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", type=Path, default=REPO / "data" / "ps3_v2_val")
    p.add_argument("--base-predictions", type=Path, required=True)
    p.add_argument("--refiner", type=Path, default=None, help="refiner model directory")
    p.add_argument(
        "--state",
        type=Path,
        default=None,
        help="instead of --refiner: a refiner run's resume state (runs/.../state.pt), to score a run in progress",
    )
    p.add_argument("--live", action="store_true", help="the refiner's live weights instead of its EMA")
    p.add_argument("--scenes", type=int, default=48)
    p.add_argument("--bands", type=Path, default=DEFAULT_BANDS)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)

    frames = list_frames(args.root, "valid", ["08"], require=["occupancy", "label", "invalid"])[: args.scenes]
    rule = HeightBandRule.read(args.bands)
    pipe = None
    if args.refiner is not None and args.state is not None:
        p.error("give --refiner or --state, not both")
    if args.refiner is not None:
        from models.pipeline import RefinementPipeline

        pipe = RefinementPipeline.from_pretrained(args.refiner, use_ema=not args.live, execution_path="eager")
    elif args.state is not None:
        from models.checkpoints import ModelCard
        from models.pipeline import RefinementPipeline
        from models.training.tasks import build_model

        state = torch.load(args.state, map_location="cpu", weights_only=True)
        saved = json.loads(state["config"])
        if saved["task"] != "refiner":
            p.error(f"{args.state} is a {saved['task']} run, not a refiner run")
        refiner = build_model(saved["model"]["architecture"], saved["model"]["config"])
        refiner.load_state_dict(state["model"])
        if not args.live:  # the EMA holds the trained parameters; buffers come from the live model
            refiner.load_state_dict(
                {**refiner.state_dict(), **state["ema"]["shadow"]}
                if "shadow" in state["ema"]
                else {**refiner.state_dict(), **state["ema"]}
            )
        refiner.eval()
        print(f"{args.state}: step {state['step']} ({'live' if args.live else 'EMA'} weights)")
        card = ModelCard(
            name=Path(args.state).stem,
            kind="refiner",
            architecture=saved["model"]["architecture"],
            config=saved["model"]["config"],
            schedule=saved.get("schedule") or {},
            notes="a training state, not an exported model",
        )
        # a training state was never saved as a model: nothing to load, the card and network replace it
        pipe = RefinementPipeline.from_pretrained(card=card, module=refiner, execution_path="eager")
    confs: dict[str, SSCConfusion] = {}
    for fr in tqdm(frames, desc="validation", unit="scene"):
        occ = read_bits(fr.occupancy_path)
        target = read_labels(fr.label_path)
        invalid = read_bits(fr.invalid_path)
        base = read_base_prediction(args.base_predictions, fr)
        preds = {"base": base, **trivial_predictions(occ, rule)}
        if pipe is not None:
            with torch.inference_mode():
                preds["refined_n1"] = pipe(occupancy=occ, base_labels=base, steps=1, tta="none").labels
                preds["refined_n1_empty_base"] = ablation_prediction(pipe, occ)
        for name, pred in preds.items():
            confs.setdefault(name, SSCConfusion()).add_raw(train_to_raw(pred), target, invalid, source=fr.key)
    out = {
        "root": str(args.root.relative_to(REPO) if args.root.is_relative_to(REPO) else args.root),
        "scenes": len(frames),
        "base_predictions": str(args.base_predictions),
        "refiner": str(args.refiner or args.state) if (args.refiner or args.state) else None,
        "refiner_weights": "live" if args.live else "ema",
        "variants": {k: SSCScores.from_confusion(c.matrix, frames=c.frames).to_dict() for k, c in confs.items()},
    }
    for k, s in out["variants"].items():
        print(f"{k:>24}: mIoU {s['miou']:6.2f}  completion IoU {s['completion_iou']:6.2f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
