#!/usr/bin/env bash
# How the bundled models (models/zoo/lmscnet-ps3-v2, models/zoo/s2d2-small-ps3-v2) are made, end to end, on
# the 2-core CPU. Every stage resumes: a run stopped at its time limit (or killed) continues from its
# state.pt when the same command runs again, and finished stages are skipped.
#   1. the pools (models/configs/pools.yaml, bit for bit, sha256 checked)        ~15 min
#   2. the base on scenes 0..159 of seed 2000                                     ~45 min
#   3. the frozen base's predictions on scenes 160..319 (never seen by the base)  ~5 min
#   4. the refiner on those scenes (s2d2-tiny, 600 steps)                        ~45 min
#   5. that refiner widened to s2d2-small, trained 600 more steps                  ~70 min idle
# The held-out and real-scan numbers are then made by the commands in docs/heldout.md (`gssc heldout
# --update-cards` writes the held-out scores into the two zoo cards). The intermediate s2d2-tiny-ps3-v2
# stays in models/candidates.
set -euo pipefail
cd "$(dirname "$0")/../.."
GSSC=.venv/bin/gssc
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}

$GSSC synth-pools --workers 2
$GSSC train base --config models/configs/train/base_lmscnet_ps3_v2.yaml --no-progress
mkdir -p models/zoo/lmscnet-ps3-v2
# the base ships its live weights (output.deploy_weights: live): the export holds no EMA file
cp runs/base_v2/export/config.json runs/base_v2/export/model.safetensors models/zoo/lmscnet-ps3-v2/
$GSSC dump-base --model models/zoo/lmscnet-ps3-v2 --root data/ps3_v2_train --sequences 00 --first 160 --limit 160 \
    --out runs/base_v2/predictions
$GSSC train refiner --config models/configs/train/refiner_s2d2_ps3_v2.yaml --no-progress
mkdir -p models/candidates/s2d2-tiny-ps3-v2
cp runs/refiner_v2/export/config.json runs/refiner_v2/export/model.safetensors runs/refiner_v2/export/model_ema.safetensors \
   models/candidates/s2d2-tiny-ps3-v2/
[ -f runs/refiner_v3/init.safetensors ] || .venv/bin/python deploy/training/widen_init.py \
    --from models/candidates/s2d2-tiny-ps3-v2 --preset s2d2-small --out runs/refiner_v3/init.safetensors
$GSSC train refiner --config models/configs/train/refiner_s2d2_small_ps3_v2.yaml --no-progress
mkdir -p models/zoo/s2d2-small-ps3-v2
cp runs/refiner_v3/export/config.json runs/refiner_v3/export/model.safetensors runs/refiner_v3/export/model_ema.safetensors \
   models/zoo/s2d2-small-ps3-v2/
printf '{\n  "base": "lmscnet-ps3-v2",\n  "refiner": "s2d2-small-ps3-v2"\n}\n' > models/zoo/deployment.json
