# The synthetic suite of issue #7's accuracy target: every scene of the renderer, seeds 2 and 3
# (seeds 0 and 1 were used to choose settings), 60 frames each, default VO settings (1000 features).
#   momentba eval eval/experiments/synthetic_suite.yaml --out eval_out/synthetic_suite --workers 2
sequences:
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
vo_config: ../configs/default.yaml
delta: 1
