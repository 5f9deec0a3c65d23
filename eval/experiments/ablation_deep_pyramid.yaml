# Ablation of the search pyramid (docs/experiments.md, "A deeper search pyramid"): 4 levels x +-8 px
# per coarse level (../configs/deep_pyramid.yaml) instead of the default 3 x 12. Compare with
# shared_clips.yaml and synthetic_suite.yaml.
#   momentba eval eval/experiments/ablation_deep_pyramid.yaml --out eval_out/ablation_deep_pyramid --workers 2
sequences:
  - {path: ../../../shared/data/kitti_odometry, name: KITTI S1}
  - {path: ../../../shared/data/tartanair_hospital_P000, name: TartanAir P000}
  - {path: "synthetic:room:60:2"}
  - {path: "synthetic:room:60:3"}
  - {path: "synthetic:corridor:60:2"}
  - {path: "synthetic:corridor:60:3"}
  - {path: "synthetic:boxes:60:2"}
  - {path: "synthetic:boxes:60:3"}
  - {path: "synthetic:hospital:60:2"}
  - {path: "synthetic:hospital:60:3"}
  - {path: "synthetic:office:60:2"}
  - {path: "synthetic:office:60:3"}
  - {path: "synthetic:warehouse:60:2"}
  - {path: "synthetic:warehouse:60:3"}
  - {path: "synthetic:street:60:2"}
  - {path: "synthetic:street:60:3"}
frontends: [ncc, learned]
covariances: [constant, anisotropic]
vo_config: ../configs/deep_pyramid.yaml
delta: 1
