# Every VO setting with its default (momentba run --config eval/configs/default.yaml).
# Sections and keys as momentba_plugin/vo/config.py documents them; unknown keys are an error.
frontend:
  kind: ncc
  covariance: anisotropic
  num_features: 1000
  min_distance_px: 10.0
  options: {}
  calibration: {}          # moment-covariance calibration; {} = the kind's defaults (vo/config.py CALIBRATION: none)
  prepare_ahead: null      # frames read and prepared ahead on background threads; 0: in line; null: learned 2, others 0
initializer:
  min_matches: 60
  ransac_iterations: 200
  ransac_seed: 0
  homography_ratio: 0.45
  chi2_2dof: 5.991
  chi2_1dof: 3.841
  min_parallax_deg: 1.0
  parallax_rank: 50
  min_triangulated: 50
  min_good_fraction: 0.75
  min_variance_px2: 1.0
  ba_min_variance_px2: 1.0
  ba_isotropic: true
  max_frames: 40
  min_track_fraction: 0.1
tracking:
  match_against: previous
  min_inliers: 25
  huber: 5.991
  pose_rounds: 4
  pose_iterations: 10
  border_px: 4.0
  drop_chi2: 25.0
mapping:
  window: 10
  ba_iterations: 15
  huber: 5.991
  min_fixed_keyframes: 2
  keyframe_min_frames: 1
  keyframe_max_frames: 10
  keyframe_tracked_ratio: 0.9
  keyframe_min_tracks: 150
  keyframe_baseline_ratio: 0.08
  keyframe_reference: last          # or covisible (ORB-SLAM's reference keyframe)
  keyframe_reference_observations: 3
  keyframe_weak_ratio: 0.0
  keyframe_busy_frames: 0
  keyframe_cull_redundancy: 0.0     # 0: no keyframe culling (ORB-SLAM 0.9)
  keyframe_cull_observers: 3
  new_point_min_parallax_deg: 1.0
  new_point_min_variance_px2: 1.0
  cull_found_ratio: 0.25
  max_keyframes: 30
  pipelined_ba: false
  ba_worker: process
relocalisation:
  max_lost_frames: 10
  keyframes: 3
  min_inliers: 30
  min_variance_px2: 4.0
  ransac_threshold_px: 4.0
  ransac_iterations: 200
  ransac_confidence: 0.99
  ransac_seed: 0
  descriptor_matching: true
  orb_features: 2000
output:
  json_every: 100
