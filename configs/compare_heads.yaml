# The learning-speed comparison of the two initial pose heads (docs/procrustes.md):
# the paper's regression head against the weighted-Procrustes head, the same start (the
# bundled weights), the same data, the same budget, at half resolution (32 x 896: every other
# HDL-64 laser, half the columns) so that both arms fit in an hour on two CPU cores:
#
#   lidarreg train configs/compare_heads.yaml --out runs/cmp_regression --set model.name=regformer_pp_kitti
#   lidarreg train configs/compare_heads.yaml --out runs/cmp_kabsch --set model.name=regformer_pp_kitti_kabsch
#   python benchmarks/plot_learning_curves.py runs/cmp_regression runs/cmp_kabsch --out docs/img/compare_heads.png
model:
  name: regformer_pp_kitti_kabsch
  overrides:
    sensor: {height: 32, width: 896, fov_up: 3.0, fov_down: -24.0, max_range: 120.0, rows: elevation, name: hdl64_half}
  init: recipes/weights/regformer_pp_kitti_sim.safetensors
  init_partial: true
data:
  source: simulator
  simulator:
    sensor: {name: hdl64_half, elevations: [2.61, 2.0, 1.26, 0.57, -0.16, -0.88, -1.57, -2.17, -2.84, -3.52, -4.22, -4.89, -5.54, -6.15, -6.78, -7.38, -8.4, -9.37, -10.22, -11.32, -12.2, -13.15, -14.24, -15.17, -16.17, -17.26, -18.21, -19.07, -20.13, -21.26, -22.11, -23.21], columns: 1042, max_range: 120.0}
    seed: 0
    length: 1000
    pairs_per_world: 2
    stride: 25
    cache_dir: .cache/sim_scans
  augment: {max_yaw_deg: 10.0, swap: 0.5}
  batch_size: 4
  num_workers: 1
optim:
  lr: 5.0e-4
schedule:
  steps: 300
  decay_steps: 2500
  start: 0
  stages:
    - {step: 0, frame_gap: [1, 5], max_yaw_deg: 5.0}
    - {step: 100, frame_gap: [1, 8], max_yaw_deg: 10.0}
    - {step: 200, frame_gap: [1, 10], max_yaw_deg: 10.0}
runtime:
  seed: 0
  deterministic: true
logging:
  every: 10
  progress: false
checkpoint:
  every: 100
  keep: 1
validation:
  every: 50
  pairs_per_seed: 2
