# The learned front-end with the separable network (eval/configs/learned_separable.yaml) on the shared
# clips, constant + anisotropic, seeds 0-2: the cells to set beside docs/results.md's learned rows
#   momentba eval eval/experiments/separable_shared_clips.yaml --out eval_out/separable_shared_clips --workers 2
sequences:
  - {path: ../../../shared/data/kitti_odometry, name: KITTI S1}
  - {path: ../../../shared/data/tartanair_hospital_P000, name: TartanAir P000}
frontends: [learned]
covariances: [constant, anisotropic]
repeats: 3
vo_config: ../configs/learned_separable.yaml
delta: 1
