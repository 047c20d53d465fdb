"""Choose a real-trained model's deployed weights (live or EMA) on validation sequence 09 and install it.

    python deploy/training/choose_real.py base|refiner EXPORT_DIR ZOO_DIR VAL_LIVE.json VAL_EMA.json

The criterion: point-level mIoU on the validation split of the variant the model makes (``base`` for a base,
``refined_n1`` for a refiner), from ``gssc realscans --split val`` with each weight set; a tie keeps the live
weights. The export holds both files; the installed model holds the chosen one only, its card naming it.
The choice is written to ``docs/training/real_v1/choice_<kind>.json``.

    python deploy/training/choose_real.py compare OUT.json LABEL=VAL.json ...

compares candidates that are not in one export (the refiner stopped at its time limit at step 135 and
installed, then resumed to its 200 steps): the same criterion over the labelled validation results, the
best named in ``OUT.json``; it installs nothing (the candidate's folder is named in its label)."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path


def compare(out: str, candidates: list[str]) -> int:
    scores = {}
    for arg in candidates:
        label, _, path = arg.partition("=")
        result = json.loads(Path(path).read_text())
        scores[label] = {
            "file": path,
            "refined_n1_point_miou": result["point_level"]["variants"]["refined_n1"]["miou"],
            "refined_n1_point_accuracy": result["point_level"]["variants"]["refined_n1"]["accuracy"],
        }
    best = max(scores, key=lambda k: scores[k]["refined_n1_point_miou"])  # first of a tie: the listed order
    record = {"criterion": "point mIoU of refined_n1, validation sequence 09", "candidates": scores, "chosen": best}
    Path(out).write_text(json.dumps(record, indent=2) + "\n")
    for k, v in scores.items():
        print(f"{k}: point mIoU {v['refined_n1_point_miou']:.2f}, accuracy {v['refined_n1_point_accuracy']:.2f}")
    print(f"-> {best}")
    return 0


def main(argv: list[str]) -> int:
    if argv and argv[0] == "compare":
        return compare(argv[1], argv[2:])
    kind, export, zoo, live_json, ema_json = argv
    variant = {"base": "base", "refiner": "refined_n1"}[kind]
    scores = {}
    for weights, path in (("live", live_json), ("ema", ema_json)):
        result = json.loads(Path(path).read_text())
        if result.get(f"{kind}_weights") != weights:
            raise SystemExit(f"{path}: scored with {kind} weights {result.get(f'{kind}_weights')!r}, not {weights!r}")
        scores[weights] = result["point_level"]["variants"][variant]["miou"]
    chosen = "ema" if scores["ema"] > scores["live"] else "live"
    export, zoo = Path(export), Path(zoo)
    card = json.loads((export / "config.json").read_text())
    zoo.mkdir(parents=True, exist_ok=True)
    keep = "model_ema.safetensors" if chosen == "ema" else "model.safetensors"
    for name in list(card["files"]):
        if name != keep:
            card["files"].pop(name)
    # the installed folder holds one weights file; loaders fall back to model.safetensors without an EMA file
    shutil.copyfile(export / keep, zoo / keep)
    for stale in {"model.safetensors", "model_ema.safetensors"} - {keep}:
        (zoo / stale).unlink(missing_ok=True)
    card["notes"] = card.get("notes", "") + (
        f" Deployed weights: the {chosen} weights, chosen on validation sequence 09 by point mIoU of {variant} "
        f"(live {scores['live']:.2f}, EMA {scores['ema']:.2f})."
    )
    (zoo / "config.json").write_text(json.dumps(card, indent=2) + "\n")
    record = {
        "kind": kind,
        "variant": variant,
        "criterion": "point mIoU, validation sequence 09",
        "scores": scores,
        "chosen": chosen,
        "installed": str(zoo),
    }
    out = Path("docs/training/real_v1") / f"choice_{kind}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=2) + "\n")
    print(f"{kind}: live {scores['live']:.2f}, EMA {scores['ema']:.2f} -> {chosen}; installed {zoo}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
