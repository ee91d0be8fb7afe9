# RegFormer++ for KITTI (HDL-64E, 64 x 1792) trained on the simulator: the bundled weights
# recipes/weights/regformer_pp_kitti_sim.safetensors (recipes.load_pretrained()).
#
# Sized for two CPU cores and trained in chunks (docs/training.md). A run started from the
# committed weights continues their schedules (schedule.start: null reads the schedule step
# recorded in model.init):
#
#   lidarreg train configs/regformer_pp_kitti_sim.yaml --max-minutes 60            # first chunk
#   lidarreg train configs/regformer_pp_kitti_sim.yaml --resume --max-minutes 60   # every next one
#
# Pairs from simulated drives through procedural cities, swapped at random (both directions),
# with a yaw augmentation and frame gaps up to 12 (schedule.stages); validation on ten held-out
# drives (seeds 2000-2009, 80 pairs) every 150 steps keeps the best model in <dir>/best.safetensors.
# The coarse pose comes from the bird's-eye-view structure search levelled by the ground planes
# (docs/bev_search.md: why); the network learns the translation residual and the refiner.
model:
  name: regformer_pp_kitti_bev
  overrides: {}
  init: recipes/weights/regformer_pp_kitti_sim.safetensors
  init_partial: true
data:
  source: simulator
  simulator:
    sensor: hdl64
    frame_gap: 10
    seed: 0
    length: 1000
    pairs_per_world: 2
    stride: 25
    dynamic: true
    cache_dir: .cache/sim_scans
  augment:
    enabled: true
    max_yaw_deg: 15.0
    max_roll_pitch_deg: 1.0
    max_translation: 0.0
    max_dropout: 0.1
    dropout_target: false
    swap: 0.5
  batch_size: 4
  shuffle: true
  num_workers: 0
optim:
  lr: 3.0e-4
  betas: [0.9, 0.999]
  eps: 1.0e-8
  weight_decay: 0.0
  grad_clip_norm: 10.0
schedule:
  steps: 10000
  decay_steps: 2500
  decay_rate: 0.7
  min_lr: 1.0e-5
  staircase: true
  warmup_steps: 0
  start: null
  stages:
    - {step: 0, frame_gap: [1, 12], max_yaw_deg: 10.0}
runtime:
  seed: 0
  deterministic: true
  device: auto
  amp: 'off'
  threads: null
  find_unused_parameters: false
logging:
  every: 10
  tensorboard: true
  progress: false
checkpoint:
  dir: runs/regformer_pp_kitti_sim
  every: 100
  keep: 2
  export: regformer_pp_kitti_sim.safetensors
validation:
  every: 150
  seeds: [2000, 2001, 2002, 2003, 2004, 2005, 2006, 2007, 2008, 2009]
  gap: 10
  pairs_per_seed: 4
  both_directions: true
  inject_true_pose: true
