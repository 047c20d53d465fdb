# Demo S2D2 refiner for the bundled deployment, trained on a 2-core CPU.
# Conditioned on the frozen demo base (lmscnet-ps3-demo): its argmax predictions on PS³ frames the
# base never trained on (frames 59..199 of seed 1000; the base used frames 0..58), written by
#   gssc dump-base --model models/legacy/lmscnet-ps3-demo --root data/ps3_mine --sequences 00 \
#       --first 59 --limit 141 --out runs/base_demo/predictions
# (frames 200..209 stay out of training: the run's checkpoints were checked on 200..203).
# The objective is the SPEC §6 loss with two deviations, forced by the CPU budget (a few hundred steps
# instead of 40 K): the auxiliary cross-entropy weight is 1.0 instead of 0.0005, and half of the
# samples train at t = 99, the only timestep N = 1 uses (t_final_fraction 0.5; the rest t ~ uniform).
# With the SPEC weights this short run learned to predict occupied classes everywhere (precision
# < 1 %: the x10 occupied and class-balanced weights against 0.02 on empty dominate before the
# network can tell empty from occupied; the first bundled refiner did that and lost 0.71 pp to its
# base). Other deviations from the paper's recipe (paper_refiner_s2d2.yaml): the s2d2-tiny width (4 channels at L0
# instead of 32), random 48x48 x/y crops centred on observed voxels (the U-Net is fully convolutional;
# full z), lr 2e-3 instead of 1e-4 (cosine to 1e-6), batch 2, and EMA decay 0.99 (0.9999 would
# average over ~10,000 steps, far more than the run has; deployment uses the EMA).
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
      limit: 141   # frames 59..199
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
  steps: 700
  batch_size: 2
  micro_batch: 1
  ema_decay: 0.99
  time_limit_s: 4200
loss:
  ce_weight: 1.0          # SPEC 0.0005 (see the header)
  t_final_fraction: 0.5   # SPEC 0 (t ~ uniform)
schedule: {num_timesteps: 100, beta_start: 1.0e-4, beta_end: 0.1}
output:
  dir: runs/refiner_demo_v2
  log_every: 5
  checkpoint_every: 50
  export_dir: runs/refiner_demo_v2/export
  onnx: false
notes: "Demo refiner trained on synthetic PS3-style pairs only (procedural scenes + HALO sweeps), conditioned on lmscnet-ps3-demo predictions; SPEC §6 objective with the auxiliary CE at 1.0 and half of the samples at t = 99 (see the config header)."
