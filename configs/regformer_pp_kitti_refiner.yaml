# The refiner stage of the bundled weights: RegFormer++ for KITTI whose coarse pose comes from the
# bird's-eye-view structure search, refined on levels 2, 1, 0 by point-to-plane steps on the cost
# volumes' learned correspondences, with the planes fitted to the dense target image and robust
# weights (recipe regformer_pp_kitti_bev_planes, docs/refinement.md).
#
# Starts from the committed weights (backbone, association, OT, pose head and the refiner; layers
# the weights do not have start afresh) and trains the refiner only
# (optim.train_only), from the coarse pose moved by up to 1 m and 2 degrees every step
# (refine_start_noise). Sized for two CPU cores and trained in chunks (docs/training.md):
#
#   lidarreg train configs/regformer_pp_kitti_refiner.yaml --max-minutes 60            # first chunk
#   lidarreg train configs/regformer_pp_kitti_refiner.yaml --resume --max-minutes 60   # every next one
#
# Validation on ten held-out drives (seeds 2000-2009, 80 pairs) every 100 steps keeps the best
# model in <dir>/best.safetensors; its levels' errors choose the output level.
model:
  name: regformer_pp_kitti_bev_planes
  overrides:
    refine_start_noise: [1.0, 2.0]
    output_level: 0
  init: recipes/weights/regformer_pp_kitti_sim.safetensors
  init_partial: true
data:
  source: simulator
  simulator:
    sensor: hdl64
    frame_gap: 10
    seed: 0
    length: 400
    pairs_per_world: 2
    stride: 25
    dynamic: true
    cache_dir: .cache/sim_scans
  augment:
    enabled: true
    max_yaw_deg: 10.0
    max_roll_pitch_deg: 1.0
    max_translation: 0.0
    max_dropout: 0.1
    dropout_target: false
    swap: 0.5
  batch_size: 4
  shuffle: true
  num_workers: 0
optim:
  lr: 1.0e-3
  betas: [0.9, 0.999]
  eps: 1.0e-8
  weight_decay: 0.0
  grad_clip_norm: 10.0
  train_only: [refiner]
schedule:
  steps: 6000
  decay_steps: 1500
  decay_rate: 0.7
  min_lr: 1.0e-5
  staircase: true
  warmup_steps: 0
  start: 0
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
  tensorboard: false
  progress: false
checkpoint:
  dir: runs/regformer_pp_kitti_refiner
  every: 50
  keep: 2
  export: regformer_pp_kitti_refiner.safetensors
validation:
  every: 100
  seeds: [2000, 2001, 2002, 2003, 2004, 2005, 2006, 2007, 2008, 2009]
  gap: 10
  pairs_per_seed: 4
  both_directions: true
  inject_true_pose: true
