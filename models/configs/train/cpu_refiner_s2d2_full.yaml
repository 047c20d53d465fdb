# The full-size S2D2 refiner (s2d2-full, 34.7 M parameters) trained from scratch on this 2-core CPU
# with the demo refiner's recipe (demo_refiner_s2d2.yaml: same data, objective, crops and schedule),
# only the width differs, and lr 1e-3 instead of 2e-3 (the wide network). About 3.2 s per step here,
# 700 steps in about 40 minutes:
#   gssc train refiner --config models/configs/train/cpu_refiner_s2d2_full.yaml
# It exists to gate the fast execution paths (issue 8) on the logits of an independently trained
# full-size network, which the widened stand-in (models/refiner/widen.py: copies of the tiny refiner's
# channels) cannot stand for:
#   gssc profile --model s2d2-full --weights runs/refiner_full_cpu/export --grid 256x256x32 --gate
# It is far from the paper's 40 K steps and is not bundled (139 MB of float32 weights).
task: refiner
name: s2d2-full-ps3-cpu
seed: 42
model:
  architecture: s2d2
  config: {preset: s2d2-full}
data:
  sources:
    - root: data/ps3_mine
      sequences: ["00"]
      first: 59
      limit: 141   # frames 59..199
      base_predictions: runs/base_demo/predictions
  crop_xy: [48, 48]
  crop_around_occupied: true
  flips: true
  rot90: true
optim:
  optimizer: adamw
  lr: 1.0e-3
  weight_decay: 0.01
  lr_schedule: cosine
  min_lr: 1.0e-6
  grad_clip: 1.0
  steps: 700
  batch_size: 2
  micro_batch: 1
  ema_decay: 0.99
  time_limit_s: 3600
loss:
  ce_weight: 1.0          # SPEC 0.0005 (see the header of demo_refiner_s2d2.yaml)
  t_final_fraction: 0.5   # SPEC 0 (t ~ uniform; the same header)
schedule: {num_timesteps: 100, beta_start: 1.0e-4, beta_end: 0.1}
output:
  dir: runs/refiner_full_cpu
  log_every: 5
  checkpoint_every: 50
  export_dir: runs/refiner_full_cpu/export
  onnx: false
notes: "Full-size S2D2 (34.7 M parameters) trained from scratch on a 2-core CPU with the demo refiner's recipe (700 steps, 48x48 crops; see the config header): an under-trained but independently trained full-size checkpoint, for gating the fast execution paths on real full-size logits. Not bundled (139 MB)."
