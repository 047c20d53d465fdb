# The synthetic-mix question for the real base, from the synthetic base (deploy/training/real_mix_ab.sh), arm D
# of two: lmscnet-ps3-v2 fine-tuned 1000 steps in one stage on the real training sequences and the synthetic
# PS3 v2 training pool drawn half and half, exactly as arm C (base_real_mix_c_real_from_synthetic.yaml)
# otherwise. Both are scored on validation sequence 09 only.
# Data: the synthetic base's own training scenes and `gssc real-targets --split train --out data/real_v1_train`
# (70 scans of sequences 00-04, 06, 07; SPEC §11; non-commercial licence). Resumable: it stops at
# optim.time_limit_s and the same command continues it.
task: base
name: lmscnet-real-mix-d
seed: 52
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
  dir: runs/real_mix_d
  log_every: 10
  checkpoint_every: 50
  export_dir: runs/real_mix_d/export
  onnx: false
  deploy_weights: live
notes: "Validation arm, not a deployed model: lmscnet-ps3-v2 fine-tuned 1000 steps on the real SemanticKITTI sample's training sequences 00-04, 06, 07 and the synthetic PS3 v2 pool (seed 2000, scenes 0-159, the synthetic base's own), drawn half and half. Data: KITTI (CC BY-NC-SA 3.0) and SemanticKITTI (CC BY-NC-SA 4.0): non-commercial research only."
