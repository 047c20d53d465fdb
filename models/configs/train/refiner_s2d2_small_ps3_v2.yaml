# The bundled refiner's second recipe, s2d2-small (8 channels at full resolution instead of the tiny preset's
# 4: the 20-class input passes through that first layer, and 4 channels proved too narrow to carry the base's
# labels through: s2d2-tiny-ps3-v2 scored 16.32 mIoU on 8 validation scenes against its base's 17.62,
# docs/training/refiner_v2/). Warm start: s2d2-tiny-ps3-v2 (600 steps of refiner_s2d2_ps3_v2.yaml) widened
# function-preservingly to s2d2-small, perturbed by 1 % of each weight's std to break the copies' symmetry:
#   .venv/bin/python deploy/training/widen_init.py --from models/candidates/s2d2-tiny-ps3-v2 \
#       --preset s2d2-small --out runs/refiner_v3/init.safetensors
# Data, objective and deviations as refiner_s2d2_ps3_v2.yaml (read its header); lr 1e-3 (a fine-tune).
task: refiner
name: s2d2-small-ps3-v2
seed: 42
model:
  architecture: s2d2
  config: {preset: s2d2-small}
  init_from: runs/refiner_v3/init.safetensors
data:
  sources:
    - root: data/ps3_v2_train
      sequences: ["00"]
      first: 160
      limit: 160   # scenes 160..319
      base_predictions: runs/base_v2/predictions
      ignore_invalid: false
  crop_xy: [48, 48]
  crop_around_occupied: true   # centred on an observed voxel: a crop with one occupied voxel breaks the LiDAR encoder's BatchNorm
  flips: true
  rot90: true
optim:
  optimizer: adamw
  lr: 1.0e-3
  weight_decay: 0.01
  lr_schedule: cosine
  min_lr: 1.0e-6
  grad_clip: 1.0
  steps: 600
  batch_size: 2
  micro_batch: 1
  ema_decay: 0.99
  time_limit_s: 9000
loss:
  ce_weight: 1.0          # SPEC 0.0005 (see the header)
  t_final_fraction: 0.5   # SPEC 0 (t ~ uniform)
schedule: {num_timesteps: 100, beta_start: 1.0e-4, beta_end: 0.1}
output:
  dir: runs/refiner_v3
  log_every: 5
  checkpoint_every: 25
  export_dir: runs/refiner_v3/export
  onnx: false
notes: "S2D2 (s2d2-small, warm-started from s2d2-tiny-ps3-v2 widened) trained on PS3 v2 synthetic pairs only, conditioned on lmscnet-ps3-v2 predictions for scenes it never trained on; SPEC §6 objective with the auxiliary CE at 1.0 and half of the samples at t = 99."
