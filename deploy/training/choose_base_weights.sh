#!/usr/bin/env bash
# The validation-seed choice between the base run's EMA and live weights (docs/heldout.md): the EMA of a
# run of a few thousand steps still carries its first steps (0.999^3000 = 5 % of the initial weights).
# Both are scored with the official semantics on the 48 scenes of validation seed 3000 (data/ps3_v2_val).
# Writes docs/training/base_weights_choice/{ema,live}.json.
set -euo pipefail
cd "$(dirname "$0")/../.."
GSSC=.venv/bin/gssc
OUT=docs/training/base_weights_choice
mkdir -p "$OUT"
$GSSC train base --config models/configs/train/base_lmscnet_ps3_v2.yaml --export-only \
    --set output.export_dir=runs/base_v2/export_both --set output.deploy_weights=ema
for w in ema live; do
  flag=""; [ "$w" = live ] && flag="--no-ema"
  $GSSC dump-base --model runs/base_v2/export_both --root data/ps3_v2_val --sequences 08 $flag \
      --out "runs/base_v2/val_predictions_$w" --overwrite
  $GSSC eval --dataset data/ps3_v2_val --predictions "runs/base_v2/val_predictions_$w" --sequences 08 \
      --json "$OUT/$w.json" --output "runs/base_v2" --no-progress
done
