# The VO-side calibration (docs/experiments.md "The VO-side calibration"): the choice scenes (every scene, seeds 0 and 1, 60 frames), learned anisotropic with the
# former size^0.30 calibration (eval/configs/learned_size_calibration.yaml), beside coarse_ambiguity_choice_off.yaml's learned rows (the default: uncalibrated)
#   momentba eval eval/experiments/size_calibration_choice.yaml --out eval_out/size_calibration_choice --workers 2
sequences:
  - {path: "synthetic:room:60:0"}
  - {path: "synthetic:room:60:1"}
  - {path: "synthetic:corridor:60:0"}
  - {path: "synthetic:corridor:60:1"}
  - {path: "synthetic:boxes:60:0"}
  - {path: "synthetic:boxes:60:1"}
  - {path: "synthetic:hospital:60:0"}
  - {path: "synthetic:hospital:60:1"}
  - {path: "synthetic:office:60:0"}
  - {path: "synthetic:office:60:1"}
  - {path: "synthetic:warehouse:60:0"}
  - {path: "synthetic:warehouse:60:1"}
  - {path: "synthetic:street:60:0"}
  - {path: "synthetic:street:60:1"}
frontends: [learned]
covariances: [anisotropic]
vo_config: ../configs/learned_size_calibration.yaml
delta: 1
