# Demo S2D2 refiner for the bundled deployment, trained on a 2-core CPU shared with other jobs.
# Conditioned on the frozen demo base (lmscnet-ps3-demo): its argmax predictions on PS³ frames the
# base never trained on (frames 59..74 and 79..94 of seed 1000; the base used frames 0..58), written by
#   gssc dump-base --model models/zoo/lmscnet-ps3-demo --root data/ps3_mine --sequences 00 \
#       --first 59 --limit 20 --out runs/base_demo/predictions  (and --first 79)
# The objective is the full SPEC §6 loss (defaults of DiffusionLossConfig). Deviations from the paper's
# recipe (paper_refiner_s2d2.yaml), forced by the CPU budget: the s2d2-tiny width (4 channels at L0
# instead of 32), random 48x48 x/y crops centred on observed voxels (the U-Net is fully convolutional; full z), a few hundred
# steps, lr 2e-3 instead of 1e-4 (cosine to 1e-6 over the short run), batch 2, and EMA decay 0.9
# (0.9999 would average over ~10,000 steps, far more than the run has; deployment uses the EMA).
task: refiner
name: s2d2-tiny-ps3-demo
seed: 42
model:
  architecture: s2d2
  config: {preset: s2d2-tiny}
data:
  sources:
    - root: data/ps3_mine
      sequences: ["00"]
      first: 59
      limit: 16
      base_predictions: runs/base_demo/predictions
    - root: data/ps3_mine
      sequences: ["00"]
      first: 79
      limit: 16
      base_predictions: runs/base_demo/predictions
  crop_xy: [48, 48]
  crop_around_occupied: true
  flips: true
  rot90: true
optim:
  optimizer: adamw
  lr: 2.0e-3
  weight_decay: 0.01
  lr_schedule: cosine
  min_lr: 1.0e-6
  grad_clip: 1.0
  steps: 80
  batch_size: 2
  micro_batch: 1
  ema_decay: 0.9
  time_limit_s: 1260
loss:
  ce_weight: 0.25   # SPEC 0.0005; raised from step 41 of this demo run (see notes)
schedule: {num_timesteps: 100, beta_start: 1.0e-4, beta_end: 0.1}
output:
  dir: runs/refiner_demo
  log_every: 5
  checkpoint_every: 10
  export_dir: runs/refiner_demo/export
  onnx: false
notes: "Demo refiner trained on synthetic PS3-style pairs only, conditioned on lmscnet-ps3-demo predictions. Started with a 150-step cosine; at step 10 resumed with the cosine shortened to 80 steps once the CPU speed (~18 s a step) was known. A check at step 30 on frames 200-201 (used by neither model) showed the SPEC objective had, this early, pushed the model to predict occupied classes in empty space (completion IoU 0.9 % vs the base's 29 %), so the run resumed from its step-40 checkpoint with the auxiliary CE weight raised from 0.0005 to 0.25; every other term as SPEC."
