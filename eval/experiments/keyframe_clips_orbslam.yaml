# The shared clips KITTI S1 and TartanAir P000 (EuRoC V1_01 micro is lost by every front-end of the
# default: docs/results.md) with eval/configs/keyframe_orbslam.yaml, ncc and learned, anisotropic
# (docs/vo.md "Keyframes"); the default's cells: docs/results.md (3 repeats)
#   momentba eval eval/experiments/keyframe_clips_orbslam.yaml --out eval_out/keyframe_clips_orbslam --workers 1 --repeats 1
sequences:
  - {path: ../../../shared/data/kitti_odometry, name: KITTI S1}
  - {path: ../../../shared/data/tartanair_hospital_P000, name: TartanAir P000}
frontends: [ncc, learned]
covariances: [anisotropic]
repeats: 3                                 # initialisation / RANSAC seeds 0, 1, 2: mean ± std per cell
vo_config: ../configs/keyframe_orbslam.yaml
delta: 1
