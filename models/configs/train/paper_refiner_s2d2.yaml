# The paper's S2D2 recipe (SPEC §6) on real SemanticKITTI: the headline denoiser (s2d2-full, 34.7 M
# parameters), full grids, AdamW lr 1e-4 weight decay 0.01, cosine to 1e-6 over 40,000 steps, no
# warm-up, grad-norm clip 1.0, fp32, global batch 4, seed 42, EMA 0.9999 every step (deployment uses
# the EMA weights), t uniform over 0..99 with a hard categorical draw from x_t, the full objective.
# base_predictions: a frozen base's predictions on the train split, e.g. from
#   gssc dump-base --model <base dir> --root /data/semantickitti --split train --out /data/scpnet_preds
# Published run: ~37 GPU-hours on 2 x H100:
#   torchrun --nproc_per_node 2 -m clients.cli train refiner --config this-file
task: refiner
name: s2d2-semantickitti
seed: 42
model:
  architecture: s2d2
  config: {preset: s2d2-full}
data:
  sources:
    - root: /data/semantickitti
      split: train
      base_predictions: /data/scpnet_preds
  crop_xy: null
  flips: true
  rot90: true
optim:
  optimizer: adamw
  lr: 1.0e-4
  weight_decay: 0.01
  lr_schedule: cosine
  min_lr: 1.0e-6
  grad_clip: 1.0
  steps: 40000
  batch_size: 4
  micro_batch: 1
  ema_decay: 0.9999
loss: {}
schedule: {num_timesteps: 100, beta_start: 1.0e-4, beta_end: 0.1}
output:
  dir: runs/s2d2_semantickitti
  log_every: 50
  checkpoint_every: 1000
  onnx: true
