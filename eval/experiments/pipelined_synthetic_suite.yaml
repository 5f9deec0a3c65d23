# The synthetic suite (synthetic_suite.yaml) with mapping.pipelined_ba on: every scene of the renderer, seeds 2 and 3
# (seeds 0 and 1 were used to choose settings), 60 frames each, default VO settings otherwise.
#   momentba eval eval/experiments/pipelined_synthetic_suite.yaml --out eval_out/pipelined_synthetic_suite --workers 2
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
vo_config: ../configs/pipelined.yaml
delta: 1
