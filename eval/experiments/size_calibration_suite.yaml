# The VO-side calibration (docs/experiments.md "The VO-side calibration"): the held-out synthetic suite (seeds 2 and 3), learned anisotropic with the
# former size^0.30 calibration (eval/configs/learned_size_calibration.yaml), beside synthetic_suite.yaml's learned anisotropic rows (the default: uncalibrated)
#   momentba eval eval/experiments/size_calibration_suite.yaml --out eval_out/size_calibration_suite --workers 2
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
covariances: [anisotropic]
vo_config: ../configs/learned_size_calibration.yaml
delta: 1
