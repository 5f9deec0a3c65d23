network:
  c1: 8
  c2: 16
  c4: 32
  desc_dim: 16
  separable: false
tau: 0.010658731870888857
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
  lr_covariance: 0.02
  tau_init: 0.05
  tau_cov_init: 0.02
  learn_sigma_w: false
  learn_eig_min: false
  tau_from: nees
  init_weights: null
  real_images: ../shared/data/handheld_unlabelled/images
  real_fraction: 0.3
  blur_px: 9.0
  blur_prob: 0.5
  score_weight: 0.2
  nll_weight: 0.1
  nll_max_error_px: 3.0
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
    separable: false
calibration:
  tau_nees: 0.010658731870888857
  pairs: 48
  tracks: 5108
  inlier_px: 3.0
  inlier_fraction: 0.6213782302270947
  within_1px: 0.38390759592795615
  median_error_px: 1.4657613013296795
  nees_mean: 2.0000129596467233
  fraction_in_95: 0.9202898550724637
  bracketed: true
  sigma_w: 15.0
  eig_min: 0.25
  eig_max: 100.0
  seed: 10000
covariance_as_trained:
  tau: 0.009306279942393303
  sigma_w: 15.000000953674316
  eig_min: 0.25
