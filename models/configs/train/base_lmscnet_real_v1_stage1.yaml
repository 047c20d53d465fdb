# lmscnet-real-v1, stage 1 of 2 (base_lmscnet_real_v1.yaml is stage 2): the bundled synthetic base (lmscnet-ps3-v2) fine-tuned on the real SemanticKITTI sample's
# training sequences 00-04, 06, 07 (70 labelled scans, SPEC §11; non-commercial licence).
# Data: `gssc real-targets --split train --out data/real_v1_train` writes, for every labelled scan, its own
# input sweep (v1.1 convention) and its target accumulated from all ten scans of its sequence the way
# SemanticKITTI's voxelizer built its own (models/realdata.py); voxels outside the partial grid's known
# region (and the official .invalid where the frame has one) are ignored. The observed surface (the scan's
# own labelled points) is part of that target.
# This stage ran on a training root whose known region left out the observed surface: a voxel counted as
# known only where its line of sight to some scan's sensor was clear, and on a grazing road that line runs
# through the neighbouring road voxels, so 3-4 % of the occupied voxels were supervised (found in the viewer's
# real scene; models/realdata.py now counts every voxel a scan's points fell in as known). It stopped by hand
# at step 800 of 1000 (its steps were cut from 2000 to 1000 at step 216, where the CPU was shared); its live
# weights only initialise stage 2.
# Resumable: it stops at optim.time_limit_s with a checkpoint, and the same command continues it.
task: base
name: lmscnet-real-v1-stage1
seed: 42
model:
  architecture: lmscnet
  config: {}
  channels_last: true
  init_from: models/zoo/lmscnet-ps3-v2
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
  lr: 1.0e-3
  weight_decay: 0.0
  lr_schedule: cosine
  min_lr: 1.0e-5
  grad_clip: 1.0
  steps: 1000
  batch_size: 2
  micro_batch: 2
  ema_decay: 0.995
  time_limit_s: 2400
output:
  dir: runs/real_base_v1
  log_every: 10
  checkpoint_every: 100
  export_dir: runs/real_base_v1/export
  onnx: false
  deploy_weights: live
notes: "LMSCNet (lmscnet-ps3-v2, synthetic PS3 v2) fine-tuned on the real SemanticKITTI sample, training sequences 00-04, 06, 07 (70 scans): accumulated partial targets, known region only; ENet class weights. Data: KITTI (CC BY-NC-SA 3.0) and SemanticKITTI (CC BY-NC-SA 4.0): these weights are for non-commercial research only."
