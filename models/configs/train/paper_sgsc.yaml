# SGSC (SPEC §7): the same denoiser architecture with separate weights, uniform source (multinomial
# diffusion), trained with the same per-step KL + Lovász + auxiliary objective and the S2D2 optimiser
# recipe. Conditioning here: the BEV of a frozen base's predictions (base_predictions) and the sweep
# occupancy through the LiDAR encoder (the paper feeds per-voxel features of a frozen LiDAR
# segmentation backbone, which this project does not ship; without base_predictions the BEV of the
# ground truth is used, logged as a warning).
task: sgsc
name: sgsc-semantickitti
seed: 42
model:
  architecture: s2d2
  config: {preset: s2d2-full}
data:
  sources:
    - root: /data/semantickitti
      split: train
      base_predictions: /data/scpnet_preds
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
  ema_decay: 0.9999
loss: {}
schedule: {num_timesteps: 100, beta_start: 1.0e-4, beta_end: 0.1}
output:
  dir: runs/sgsc_semantickitti
  log_every: 50
  checkpoint_every: 1000
