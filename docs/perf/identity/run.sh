# heldout on 2 scenes of validation seed 3000 with the synthetic pair, the code before issue 26 (ef8e67b) and after
set -e
export OMP_NUM_THREADS=1
cd /work/old_ef8e67b
PYTHONPATH=/work/old_ef8e67b nice -n 10 /work/main/.venv/bin/python -m clients.cli heldout --scenes 2 --seed 3000 --subset 0 \
  --base models/zoo/lmscnet-ps3-v2 --refiner models/zoo/s2d2-small-ps3-v2 --json /work/main/runs/identity_before.json
cd /work/main
nice -n 10 .venv/bin/gssc heldout --scenes 2 --seed 3000 --subset 0 --base lmscnet-ps3-v2 --refiner s2d2-small-ps3-v2 \
  --json /work/main/runs/identity_after.json
