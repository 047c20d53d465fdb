#!/usr/bin/env bash
# Does mixing the synthetic pool into the real base's training help on real scans? Two designs of two arms
# each, the arms of a design identical but for the data:
#   from the installed real base (models/zoo/lmscnet-real-v1), 300 more steps:
#     A  base_real_mix_a_real.yaml                    the 70 real training scans (sequences 00-04, 06, 07) alone
#     B  base_real_mix_b_mixed.yaml                   those and the synthetic base's own 160 PS3 v2 scenes, half and half
#   from the synthetic base (models/zoo/lmscnet-ps3-v2), 1000 steps in one stage:
#     C  base_real_mix_c_real_from_synthetic.yaml     the real scans alone
#     D  base_real_mix_d_mixed_from_synthetic.yaml    real and synthetic, half and half
# Every base is scored at the labelled points of validation sequence 09 beside the installed real base and
# the synthetic-only base, with paired bootstrap intervals over the scans (real_mix_compare.py). Validation
# only: held-out sequence 08 has been scored once, with the installed pair, and is not used here.
# Every stage resumes (targets and scenes already written are kept; a run continues from its state.pt).
set -euo pipefail
cd "$(dirname "$0")/../.."
GSSC=.venv/bin/gssc
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}
OUT=docs/training/real_mix
mkdir -p "$OUT"

$GSSC real-targets --split train --out data/real_v1_train --no-progress
$GSSC synth --seed 2000 --scenes 160 --split-name 00 --out data/ps3_v2_train --workers 2
for arm in a_real b_mixed c_real_from_synthetic d_mixed_from_synthetic; do
    run=runs/real_mix_${arm%%_*}
    $GSSC train base --config "models/configs/train/base_real_mix_$arm.yaml" --no-progress 2>>"$OUT/${arm}_train.log"
    cp "$run/metrics.jsonl" "$OUT/${arm}_metrics.jsonl"
    $GSSC plot-run "$run/metrics.jsonl" --png "$OUT/${arm}_loss.png"
done
.venv/bin/python deploy/training/real_mix_compare.py --split val --json "$OUT/val_09_arms.json" \
    --markdown "$OUT/val_09_arms.md" \
    ps3_v2=models/zoo/lmscnet-ps3-v2 real_v1=models/zoo/lmscnet-real-v1 \
    A_real=runs/real_mix_a/export:live B_mixed=runs/real_mix_b/export:live \
    C_real=runs/real_mix_c/export:live D_mixed=runs/real_mix_d/export:live \
    --pair B_mixed-A_real --pair A_real-real_v1 --pair D_mixed-C_real --pair C_real-real_v1 --pair real_v1-ps3_v2
