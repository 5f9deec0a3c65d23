# Ablation of initializer.ba_isotropic (docs/experiments.md, "The first map and the initial two-view BA"):
# the initial two-view BA with the ellipses' shapes instead of their size only. Compare with
# shared_clips.yaml and synthetic_suite.yaml (the default, ba_isotropic: true).
#   momentba eval eval/experiments/ablation_init_ba_anisotropic.yaml --out eval_out/ablation_init_ba --workers 2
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
vo_config: {initializer: {ba_isotropic: false}}
delta: 1
