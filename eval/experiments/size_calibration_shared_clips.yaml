# The VO-side calibration (docs/experiments.md "The VO-side calibration"): the shared clips KITTI S1 and TartanAir P000 (the test set), learned anisotropic with the
# former size^0.30 calibration (eval/configs/learned_size_calibration.yaml), beside shared_clips.yaml's learned anisotropic rows (the default: uncalibrated)
#   momentba eval eval/experiments/size_calibration_shared_clips.yaml --out eval_out/size_calibration_shared_clips --workers 2
sequences:
  - {path: ../../../shared/data/kitti_odometry, name: KITTI S1}
  - {path: ../../../shared/data/tartanair_hospital_P000, name: TartanAir P000}
frontends: [learned]
covariances: [anisotropic]
repeats: 3
vo_config: ../configs/learned_size_calibration.yaml
delta: 1
