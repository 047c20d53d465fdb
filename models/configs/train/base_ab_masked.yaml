# Arm "masked" of the validation-seed choice of the base's training target (deploy/training/choose_base_target.sh):
# the recipe of base_ab_complete.yaml with the drive mask as the target (the .invalid voxels ignored).
task: base
name: lmscnet-ps3-ab-masked
seed: 42
model:
  architecture: lmscnet
  config: {}
  channels_last: true   # the 3D heads on channels-last activations: 1.5x faster steps on this CPU
data:
  sources:
    - root: data/ps3_v2_train
      sequences: ["00"]
      first: 0
      limit: 160        # scenes 0..159 of seed 2000; the refiner trains on 160..319, never seen by the base
      ignore_invalid: true
  crop_xy: [64, 64]
  crop_around_occupied: false
  flips: true
  rot90: true
optim:
  optimizer: adam
  lr: 2.0e-3
  weight_decay: 0.0
  lr_schedule: cosine
  min_lr: 2.0e-5
  grad_clip: 1.0
  steps: 4000
  batch_size: 2
  micro_batch: 2
  ema_decay: 0.999
  time_limit_s: 1200
output:
  dir: runs/base_ab_masked
  log_every: 10
  checkpoint_every: 100
  export_dir: runs/base_ab_masked/export
  onnx: false
notes: "LMSCNet trained on PS3 v2 synthetic pairs only (procedural scenes, HALO sweeps, SemanticKITTI masks from a simulated drive), the drive mask as the target (invalid voxels ignored)."
