# The shared clips (the test set: reported, not used to choose) with the learned tracker's coarse-level
# ambiguity covariance, weight 0.25 (TrackerOptions.coarse_ambiguity; docs/covariance.md "A wrong coarse choice"),
# beside shared_clips.yaml's learned anisotropic rows (without it, the default)
#   momentba eval eval/experiments/coarse_ambiguity_shared_clips.yaml --out eval_out/coarse_ambiguity_shared_clips --workers 2
sequences:
  - {path: ../../../shared/data/kitti_odometry, name: KITTI S1}
  - {path: ../../../shared/data/tartanair_hospital_P000, name: TartanAir P000}
frontends: [learned]
covariances: [anisotropic]
repeats: 3                                 # initialisation / RANSAC seeds 0, 1, 2: mean ± std per cell
vo_config: ../configs/coarse_ambiguity.yaml
delta: 1
