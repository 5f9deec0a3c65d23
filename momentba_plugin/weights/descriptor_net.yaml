network:
  c1: 8
  c2: 16
  c4: 32
  desc_dim: 16
tau: 0.010662324503285804
stride: 2
training:
  steps: 2400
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
  nll_weight: 0.1
  eig_min: 0.25
  eig_max: 100.0
  sigma_w: 15.0
  pair_fraction: 0.5
  max_gap: 3
  render_frames: 6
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
  inlier_fraction: 0.6292816598160109
  within_1px: 0.38970444313955765
  median_error_px: 1.4788365146703641
  nees_mean: 2.000013911374741
  fraction_in_95: 0.9275272161741835
  bracketed: true
  sigma_w: 15.0
  eig_min: 0.25
  eig_max: 100.0
  seed: 10000
