# s2d2-small-real-v1: the bundled synthetic refiner (s2d2-small-ps3-v2) fine-tuned on the real sample's
# training sequences 00-04, 06, 07, conditioned on lmscnet-real-v1's predictions for the same scans:
#   gssc dump-base --model models/zoo/lmscnet-real-v1 --root data/real_v1_train \
#       --sequences 00,01,02,03,04,06,07 --out runs/real_base_v1s2/predictions
# (the base trained on these scans, so its predictions here are better than on unseen streets: only 70
# scans of 7 places exist, too few to hold some out of the base for the refiner).
# Targets as base_lmscnet_real_v1.yaml (accumulated partial targets, known region only). The objective is
# the one of the synthetic refiner (refiner_s2d2_ps3_v2.yaml): SPEC §6 with the auxiliary CE at 1.0 and
# half of the samples at t = 99, the only timestep N = 1 uses. Choices on validation sequence 09
# (docs/training/real_v1/): the weights (live / EMA). Resumable as every run.
task: refiner
name: s2d2-small-real-v1
seed: 42
model:
  architecture: s2d2
  config: {preset: s2d2-small}
  init_from: models/zoo/s2d2-small-ps3-v2/model_ema.safetensors
data:
  sources:
    - root: data/real_v1_train
      sequences: ["00", "01", "02", "03", "04", "06", "07"]
      base_predictions: runs/real_base_v1s2/predictions
      ignore_invalid: true
  crop_xy: [48, 48]
  crop_around_occupied: true   # centred on an observed voxel: a crop with one occupied voxel breaks the LiDAR encoder's BatchNorm
  flips: true
  rot90: true
optim:
  optimizer: adamw
  lr: 5.0e-4
  weight_decay: 0.01
  lr_schedule: cosine
  min_lr: 1.0e-6
  grad_clip: 1.0
  steps: 200
  batch_size: 2
  micro_batch: 1
  ema_decay: 0.99
  time_limit_s: 1500
loss:
  ce_weight: 1.0
  t_final_fraction: 0.5
schedule: {num_timesteps: 100, beta_start: 1.0e-4, beta_end: 0.1}
output:
  dir: runs/real_refiner_v1
  log_every: 5
  checkpoint_every: 25
  export_dir: runs/real_refiner_v1/export
  onnx: false
notes: "S2D2 (s2d2-small-ps3-v2, synthetic PS3 v2) fine-tuned on the real SemanticKITTI sample, training sequences 00-04, 06, 07 (70 scans), conditioned on lmscnet-real-v1's predictions: accumulated partial targets, known region only. Data: KITTI (CC BY-NC-SA 3.0) and SemanticKITTI (CC BY-NC-SA 4.0): these weights are for non-commercial research only."
