# Arm "complete" of the validation-seed choice of the base's training target (deploy/training/choose_base_target.sh):
# LMSCNet on scenes 0..159 of seed 2000 with the complete synthetic ground truth as the target
# (ignore_invalid: false), LMSCNet's own class weights 1 / ln(count), 64x64 crops, batch 2, Adam 2e-3,
# stopped after optim.time_limit_s = 1200 s side by side with arm "masked" (base_ab_masked.yaml, one
# thread each). On the 48 validation scenes of seed 3000 it predicted empty almost everywhere (mIoU 0.00,
# completion IoU 0.05) against the masked arm's 1.29 / 31.82: docs/training/base_target_choice/.
task: base
name: lmscnet-ps3-ab-complete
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
      ignore_invalid: false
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
  dir: runs/base_ab_complete
  log_every: 10
  checkpoint_every: 100
  export_dir: runs/base_ab_complete/export
  onnx: false
notes: "LMSCNet trained on PS3 v2 synthetic pairs only (procedural scenes, HALO sweeps, SemanticKITTI masks from a simulated drive), complete synthetic ground truth as the target."
