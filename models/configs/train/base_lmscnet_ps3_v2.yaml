# The bundled base lmscnet-ps3-v2, trained on this 2-core CPU on PS3 v2 pairs (models/configs/pools.yaml:
# SemanticKITTI masks from a simulated drive; `gssc synth-pools` regenerates them bit for bit).
# Training target: the drive mask (the .invalid voxels ignored), chosen on validation seed 3000 over the
# complete synthetic ground truth (deploy/training/choose_base_target.sh: the two arms base_ab_*.yaml,
# 20 minutes each with LMSCNet's own weights: masked 1.29 mIoU / 31.82 completion IoU, complete
# 0.00 / 0.05). The arms showed the second change: LMSCNet's weights 1 / ln(count) weigh an occupied
# class only 1.3-1.9x empty, and a short run answers with empty almost everywhere; this run uses ENet's
# 1 / ln(1.1 + fraction) (SPEC §6 fractions: occupied 7-8x empty). The target choice was not re-measured
# under the new weights.
# Other deviations from the paper's recipe (paper_base_lmscnet.yaml), forced by the CPU: random 64x64 x/y
# crops with full z (LMSCNet is fully convolutional in x and y), batch 2, a few thousand steps with a
# cosine decay instead of 80 epochs at x0.98 per epoch, EMA 0.999, the 3D heads on channels-last
# activations (1.5x faster steps). The run stopped at its time limit at step 2,630 of 3,000 (45 min). Resumable: it stops at optim.time_limit_s with a checkpoint and
# `gssc train` continues it from runs/base_v2/state.pt.
task: base
name: lmscnet-ps3-v2
seed: 42
model:
  architecture: lmscnet
  config: {}
  channels_last: true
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
loss:
  class_weights: enet
  enet_c: 1.1
optim:
  optimizer: adam
  lr: 2.0e-3
  weight_decay: 0.0
  lr_schedule: cosine
  min_lr: 2.0e-5
  grad_clip: 1.0
  steps: 3000
  batch_size: 2
  micro_batch: 2
  ema_decay: 0.999
  time_limit_s: 2700
output:
  dir: runs/base_v2
  log_every: 10
  checkpoint_every: 100
  export_dir: runs/base_v2/export
  onnx: false
  # the live weights, chosen on validation seed 3000 over the EMA (deploy/training/choose_base_weights.sh:
  # live 17.04 mIoU / 51.21 completion IoU, EMA 15.39 / 47.71; the EMA of a 2,630-step run still carries
  # its first steps)
  deploy_weights: live
notes: "LMSCNet trained on PS3 v2 synthetic pairs only (procedural scenes, HALO sweeps, SemanticKITTI masks from a simulated drive); the drive mask as the target; ENet class weights."
