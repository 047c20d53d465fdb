#!/usr/bin/env bash
# The validation-seed choice of the base's training target (docs/heldout.md, "Choosing the training target"):
# the two arms of models/configs/train/base_ab_{complete,masked}.yaml, trained for the same wall time
# (optim.time_limit_s 1200 s, one thread each, side by side), exported from their checkpoints and scored with
# the official semantics on the 48 scenes of the validation seed 3000 (data/ps3_v2_val, `gssc synth-pools`).
# Train both first (side by side, one thread each):
#   OMP_NUM_THREADS=1 gssc train base --config models/configs/train/base_ab_complete.yaml &
#   OMP_NUM_THREADS=1 gssc train base --config models/configs/train/base_ab_masked.yaml
# Writes docs/training/base_target_choice/{complete,masked}.json.
set -euo pipefail
cd "$(dirname "$0")/../.."
GSSC=.venv/bin/gssc
OUT=docs/training/base_target_choice
mkdir -p "$OUT"
for arm in complete masked; do
  cfg=models/configs/train/base_ab_$arm.yaml; run=runs/base_ab_$arm
  $GSSC train base --config "$cfg" --export-only --set output.export_dir="$run/export_ab"
  $GSSC dump-base --model "$run/export_ab" --root data/ps3_v2_val --sequences 08 \
      --out "$run/val_predictions" --overwrite
  $GSSC eval --dataset data/ps3_v2_val --predictions "$run/val_predictions" --sequences 08 \
      --json "$OUT/$arm.json" --output "$run" --no-progress
done
