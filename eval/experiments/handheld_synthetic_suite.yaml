# The synthetic suite (synthetic_suite.yaml: every scene, seeds 2 and 3, 60 frames) with the learned
# front-end's network trained with real handheld frames (eval/configs/learned_handheld.yaml), beside that file's learned rows
#   momentba eval eval/experiments/handheld_synthetic_suite.yaml --out eval_out/handheld_synthetic_suite --workers 2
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
frontends: [learned]
covariances: [constant, anisotropic]
vo_config: ../configs/learned_handheld.yaml
delta: 1
