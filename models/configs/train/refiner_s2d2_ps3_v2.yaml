# The bundled refiner, trained on this 2-core CPU on PS3 v2 pairs (models/configs/pools.yaml), conditioned
# on the frozen bundled base (lmscnet-ps3-v2): its argmax predictions on scenes 160..319 of seed 2000,
# which the base never trained on (it used 0..159), written by
#   gssc dump-base --model models/candidates/lmscnet-ps3-v2 --root data/ps3_v2_train --sequences 00 \
#       --first 160 --limit 160 --out runs/base_v2/predictions
# Training target: the complete synthetic ground truth, as for the base (chosen on validation seed 3000,
# docs/heldout.md). The objective is the SPEC §6 loss with the two deviations of the earlier CPU refiner,
# forced by a run of hundreds instead of 40 K steps: the auxiliary CE weight 1.0 instead of 0.0005, and
# half of the samples at t = 99, the only timestep N = 1 uses (t_final_fraction 0.5; the rest t ~ uniform).
# Other deviations from paper_refiner_s2d2.yaml: the s2d2-tiny width, random 48x48 x/y crops (full z) centred on observed voxels,
# lr 2e-3 (cosine to 1e-6), batch 2, EMA 0.99. Resumable: it stops at optim.time_limit_s with a checkpoint.
task: refiner
name: s2d2-tiny-ps3-v2
seed: 42
model:
  architecture: s2d2
  config: {preset: s2d2-tiny}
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
  lr: 2.0e-3
  weight_decay: 0.01
  lr_schedule: cosine
  min_lr: 1.0e-6
  grad_clip: 1.0
  steps: 600
  batch_size: 2
  micro_batch: 1
  ema_decay: 0.99
  time_limit_s: 1620
loss:
  ce_weight: 1.0          # SPEC 0.0005 (see the header)
  t_final_fraction: 0.5   # SPEC 0 (t ~ uniform)
schedule: {num_timesteps: 100, beta_start: 1.0e-4, beta_end: 0.1}
output:
  dir: runs/refiner_v2
  log_every: 5
  checkpoint_every: 25
  export_dir: runs/refiner_v2/export
  onnx: false
notes: "S2D2 (s2d2-tiny) trained on PS3 v2 synthetic pairs only, conditioned on lmscnet-ps3-v2 predictions for scenes it never trained on; SPEC §6 objective with the auxiliary CE at 1.0 and half of the samples at t = 99."
