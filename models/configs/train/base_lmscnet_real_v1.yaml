# lmscnet-real-v1, stage 2 of 2: stage 1 (base_lmscnet_real_v1_stage1.yaml: lmscnet-ps3-v2 fine-tuned 800
# steps on the real training sequences with a known region that left out most observed surface voxels)
# trained on the corrected root: `gssc real-targets --split train --out data/real_v1_train` writes, for every
# labelled scan of sequences 00-04, 06, 07 (70 scans, SPEC §11; non-commercial licence), its own input sweep
# (v1.1) and its target accumulated from all ten scans of its sequence the way SemanticKITTI's voxelizer built
# its own (models/realdata.py), known where a scan's points fell or where no sensor position is hidden, never
# on the official .invalid; the rest is ignored.
# Choices on validation sequence 09 (docs/training/real_v1/): the weights (live / EMA).
# Resumable: it stops at optim.time_limit_s with a checkpoint, and the same command continues it.
task: base
name: lmscnet-real-v1
seed: 43
model:
  architecture: lmscnet
  config: {}
  channels_last: true
  init_from: runs/real_base_v1/export
data:
  sources:
    - root: data/real_v1_train
      sequences: ["00", "01", "02", "03", "04", "06", "07"]
      ignore_invalid: true
  crop_xy: [64, 64]
  crop_around_occupied: false
  flips: true
  rot90: true    # as the synthetic runs: the D4 test-time views feed the models rotated scenes too
loss:
  class_weights: enet
  enet_c: 1.1
optim:
  optimizer: adam
  lr: 5.0e-4
  weight_decay: 0.0
  lr_schedule: cosine
  min_lr: 1.0e-5
  grad_clip: 1.0
  steps: 500
  batch_size: 2
  micro_batch: 2
  ema_decay: 0.99
  time_limit_s: 1500
output:
  dir: runs/real_base_v1s2
  log_every: 10
  checkpoint_every: 50
  export_dir: runs/real_base_v1s2/export
  onnx: false
  deploy_weights: ema   # the export holds both; deploy/training/choose_real.py picks one on validation
notes: "LMSCNet (lmscnet-ps3-v2, synthetic PS3 v2) fine-tuned on the real SemanticKITTI sample, training sequences 00-04, 06, 07 (70 scans), in two stages (base_lmscnet_real_v1_stage1.yaml, base_lmscnet_real_v1.yaml): accumulated partial targets, known region only; ENet class weights. Data: KITTI (CC BY-NC-SA 3.0) and SemanticKITTI (CC BY-NC-SA 4.0): these weights are for non-commercial research only."
