# Demo base for the bundled deployment: LMSCNet trained on PS³ synthetic pairs on a 2-core CPU.
# Budget ~15-20 min of a heavily shared CPU. Deviations from the paper's recipe (paper_base_lmscnet.yaml), all
# forced by the budget: random 64x64 x/y crops (LMSCNet is fully convolutional in x and y, so the
# crops are cheaper steps of the same model), a few hundred steps instead of 80 epochs, a cosine
# decay of Adam's learning rate over the short run instead of x0.98 per epoch, and EMA decay 0.99
# (0.9999 would average over far more steps than the run has).
task: base
name: lmscnet-ps3-demo
seed: 42
model:
  architecture: lmscnet
  config: {}
data:
  sources:
    - root: data/ps3_mine
      sequences: ["00"]
      first: 0
      limit: 59   # frames 0..58 (seed 1000); the refiner trains on later frames the base never saw
  crop_xy: [64, 64]
  crop_around_occupied: true
  flips: true
  rot90: true
optim:
  optimizer: adam
  lr: 1.0e-3
  weight_decay: 0.0
  lr_schedule: cosine
  min_lr: 1.0e-5
  grad_clip: 1.0
  steps: 300
  batch_size: 2
  micro_batch: 2
  ema_decay: 0.99
  time_limit_s: 1200
output:
  dir: runs/base_demo
  log_every: 5
  checkpoint_every: 25
  export_dir: runs/base_demo/export
  onnx: false
notes: "Demo base trained on synthetic PS3-style pairs (procedural scenes + HALO sweeps) only. Two stages: steps 1-150 with uniformly random crops (cosine over 150 steps), then resumed with the cosine stretched to 300 steps and crops centred on observed voxels (after stage one the model still predicted empty almost everywhere)."
