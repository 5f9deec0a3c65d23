# mapping.pipelined_ba off: the shared clips (KITTI S1, TartanAir P000), ncc + learned,
# constant + anisotropic, side by side with pipelined_shared_clips_on.yaml
#   momentba eval eval/experiments/pipelined_shared_clips_off.yaml --out eval_out/pipelined_shared_clips_off --workers 2
sequences:
  - {path: ../../../shared/data/kitti_odometry, name: KITTI S1}
  - {path: ../../../shared/data/tartanair_hospital_P000, name: TartanAir P000}
frontends: [ncc, learned]
covariances: [constant, anisotropic]
vo_config: ../configs/default.yaml
delta: 1
