# The shared-clips table of docs/results.md (make results):
#   momentba eval eval/experiments/shared_clips.yaml --out eval_out/shared_clips --workers 2
# Paths are relative to this file (the shared data sits beside the project at ../shared/data).
sequences:
  - {path: ../../../shared/data/kitti_odometry, name: KITTI S1}
  - {path: ../../../shared/data/tartanair_hospital_P000, name: TartanAir P000}
  - {path: ../../../shared/data/euroc_V1_01_micro, name: EuRoC V1_01 micro}
frontends: [ncc, learned, orb]
covariances: [constant, anisotropic]
references: [opencv]                      # the OpenCV two-view VO (evaluation/reference.py), once per clip
repeats: 3                                 # initialisation / RANSAC seeds 0, 1, 2: mean ± std per cell
vo_config: ../configs/default.yaml
delta: 1
