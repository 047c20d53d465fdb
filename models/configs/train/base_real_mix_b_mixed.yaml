# The synthetic-mix question for the real base (issue: "mix the synthetic pools in if validation says so"),
# arm B of two: the installed real base (models/zoo/lmscnet-real-v1) fine-tuned 300 more steps
# on the real training sequences and the synthetic PS3 v2 training pool drawn half and half, exactly as arm A
# (base_real_mix_a_real.yaml) otherwise. Both arms are scored on validation sequence 09 only (deploy/training/real_mix_ab.sh).
# Data: the synthetic base's own training scenes and `gssc real-targets --split train --out data/real_v1_train` (70 scans of sequences 00-04, 06, 07; SPEC
# §11; non-commercial licence). Resumable: it stops at optim.time_limit_s and the same command continues it.
task: base
name: lmscnet-real-mix-b
seed: 51
model:
  architecture: lmscnet
  config: {}
  channels_last: true
  init_from: models/zoo/lmscnet-real-v1
data:
  sources:
    - root: data/real_v1_train
      sequences: ["00", "01", "02", "03", "04", "06", "07"]
      ignore_invalid: true
      weight: 1.0
    - root: data/ps3_v2_train  # `gssc synth --seed 2000 --scenes 160 --split-name 00`: scenes 0..159 of the train pool
      sequences: ["00"]
      first: 0
      limit: 160
      ignore_invalid: true
      weight: 1.0
  weighted: true  # each sample draws its source with probability 1/2
  crop_xy: [64, 64]
  crop_around_occupied: false
  flips: true
  rot90: true
loss:
  class_weights: enet
  enet_c: 1.1
optim:
  optimizer: adam
  lr: 2.5e-4
  weight_decay: 0.0
  lr_schedule: cosine
  min_lr: 1.0e-5
  grad_clip: 1.0
  steps: 300
  batch_size: 2
  micro_batch: 2
  ema_decay: 0.99
  time_limit_s: 1500
output:
  dir: runs/real_mix_b
  log_every: 10
  checkpoint_every: 50
  export_dir: runs/real_mix_b/export
  onnx: false
  deploy_weights: live
notes: "Validation arm, not a deployed model: lmscnet-real-v1 fine-tuned 300 more steps on the real SemanticKITTI sample's training sequences 00-04, 06, 07 and the synthetic PS3 v2 pool (seed 2000, scenes 0-159, the synthetic base's own), drawn half and half. Data: KITTI (CC BY-NC-SA 3.0) and SemanticKITTI (CC BY-NC-SA 4.0): non-commercial research only."
