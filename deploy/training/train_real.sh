#!/usr/bin/env bash
# How the real-trained pair (models/zoo/lmscnet-real-v1, models/zoo/s2d2-small-real-v1) is made from the real
# SemanticKITTI sample (../shared/data/real/semantickitti_sample_v1.0; non-commercial licence, SPEC §11), on
# the 2-core CPU. Every stage resumes: a training run stopped at its time limit (or killed) continues from its
# state.pt when the same command runs again; finished target frames and base predictions are kept.
#   1. training targets for sequences 00-04, 06, 07 (70 scans) and validation 09        ~20 min
#   2. the base: lmscnet-ps3-v2 fine-tuned in two stages (base_lmscnet_real_v1_stage1.yaml, 800 steps on a
#      root whose known region left out the observed surface; base_lmscnet_real_v1.yaml, 500 steps on the
#      corrected root; to redo stage 1 as it ran, write its root with models/realdata.py at commit 8536806)  ~60 min
#   3. its weights (live / EMA) chosen on validation sequence 09 (base variants only)      ~3 min
#   4. the base's predictions on the 70 training scans                                     ~4 min
#   5. the refiner: s2d2-small-ps3-v2 fine-tuned on them (refiner_s2d2_small_real_v1.yaml) ~40 min
#   6. its weights (live / EMA, step 135 / 200) chosen on validation sequence 09 (N = 1) ~12 min
# Held-out sequence 08 is then scored once with the chosen pair (docs/results/real/, README "Real scans").
set -euo pipefail
cd "$(dirname "$0")/../.."
GSSC=.venv/bin/gssc
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
OUT=docs/training/real_v1
mkdir -p "$OUT"

$GSSC real-targets --split train --out data/real_v1_train --no-progress
[ -f runs/real_base_v1/export/config.json ] || $GSSC train base --config models/configs/train/base_lmscnet_real_v1_stage1.yaml --no-progress
$GSSC train base --config models/configs/train/base_lmscnet_real_v1.yaml --no-progress
for w in live ema; do
    [ -f "$OUT/val_base_$w.json" ] || $GSSC realscans --split val --base runs/real_base_v1s2/export --base-weights "$w" \
        --variants base,trivial_height_bands,trivial_all_road --no-progress --json "$OUT/val_base_$w.json"
done
.venv/bin/python deploy/training/choose_real.py base runs/real_base_v1s2/export models/zoo/lmscnet-real-v1 \
    "$OUT/val_base_live.json" "$OUT/val_base_ema.json"
$GSSC dump-base --model models/zoo/lmscnet-real-v1 --root data/real_v1_train --sequences 00,01,02,03,04,06,07 \
    --out runs/real_base_v1s2/predictions
# The refiner's run stops at its 1500 s time limit and resumes when the command runs again. Its first run stopped
# at step 135: both weight sets were scored on 09 (val_refiner_{live,ema}_step135.json) and the EMA installed
# (choice_refiner.json). Resumed to its 200 steps (two more runs), both were scored again (val_refiner_{live,ema}.json);
# the step-135 EMA still scores best on 09, so it stays installed (choice_refiner_steps.json).
$GSSC train refiner --config models/configs/train/refiner_s2d2_small_real_v1.yaml --no-progress
for w in live ema; do
    [ -f "$OUT/val_refiner_$w.json" ] || $GSSC realscans --split val --base models/zoo/lmscnet-real-v1 \
        --refiner runs/real_refiner_v1/export --refiner-weights "$w" --variants base,refined_n1 --no-progress \
        --json "$OUT/val_refiner_$w.json" --markdown "$OUT/val_refiner_$w.md"
done
.venv/bin/python deploy/training/choose_real.py compare "$OUT/choice_refiner_steps.json" \
    "step 135 EMA (installed, models/zoo/s2d2-small-real-v1)=$OUT/val_refiner_ema_step135.json" \
    "step 135 live=$OUT/val_refiner_live_step135.json" \
    "step 200 live (runs/real_refiner_v1/export)=$OUT/val_refiner_live.json" \
    "step 200 EMA (runs/real_refiner_v1/export)=$OUT/val_refiner_ema.json"
# Held-out sequence 08, scored once with the installed pair (every variant), and the cards' scores from it:
[ -f docs/results/real/heldout_08_real_v1_pair.json ] || $GSSC realscans --split heldout --base lmscnet-real-v1 \
    --refiner s2d2-small-real-v1 --no-progress --json docs/results/real/heldout_08_real_v1_pair.json \
    --markdown docs/results/real/heldout_08_real_v1_pair.md --png docs/results/real/heldout_08_real_v1_pair.png
.venv/bin/python deploy/training/card_real_scores.py docs/results/real/heldout_08_real_v1_pair.json \
    models/zoo/lmscnet-real-v1 models/zoo/s2d2-small-real-v1
