# The paper's LMSCNet recipe (SPEC §9) on real SemanticKITTI: full 256x256x32 grids, Adam 1e-3
# decayed x0.98 per epoch, 80 epochs of the official voxel train split (every 5th of 19,130 frames,
# about 3,826) at batch 4 (80 x 3826 / 4 = 76,520 steps), random x/y flips, multi-scale CE with 1/ln(f + 0.001) weights.
# Point data.sources[0].root at a SemanticKITTI root (sequences/XX/voxels/*.{bin,label,invalid}).
# Multi-GPU: torchrun --nproc_per_node 4 -m clients.cli train base --config this-file
task: base
name: lmscnet-semantickitti
seed: 42
model:
  architecture: lmscnet
  config: {}
data:
  sources:
    - root: /data/semantickitti
      split: train
  crop_xy: null
  flips: true
  rot90: false
optim:
  optimizer: adam
  lr: 1.0e-3
  weight_decay: 0.0
  lr_schedule: exponential_epoch
  gamma: 0.98
  grad_clip: null
  steps: 76520
  batch_size: 4
  micro_batch: 1
  ema_decay: 0.9999
output:
  dir: runs/lmscnet_semantickitti
  log_every: 50
  checkpoint_every: 1000
  onnx: false
