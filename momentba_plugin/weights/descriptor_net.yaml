network:
  c1: 8
  c2: 16
  c4: 32
  desc_dim: 16
tau: 0.012599210498948727
stride: 2
training:
  steps: 3000
  seed: 0
  batch: 6
  points: 96
  crop:
  - 128
  - 192
  radius: 20
  max_offset: 6.0
  lr: 0.002
  tau_init: 0.05
  score_weight: 0.2
  render_fraction: 0.5
  checkpoint_every: 250
  log_every: 50
  threads: 1
  network:
    c1: 8
    c2: 16
    c4: 32
    desc_dim: 16
calibration:
  pairs: 48
  tracks: 5109
  inlier_px: 3.0
  inlier_fraction: 0.6619690741828146
  within_1px: 0.4445096887844979
  median_error_px: 1.2189186575572193
  nees_mean: 1.7716799769369977
  seed: 10000
