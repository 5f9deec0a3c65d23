# The held-out check of TrackerOptions.coarse_ambiguity (docs/covariance.md "A wrong coarse choice"): the synthetic
# suite (synthetic_suite.yaml's sequences: every scene, seeds 2 and 3, 60 frames), learned anisotropic, with the
# term (weight 0.25), beside coarse_ambiguity_suite_off.yaml (without it)
#   momentba eval eval/experiments/coarse_ambiguity_suite.yaml --out eval_out/coarse_ambiguity_suite --workers 2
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
vo_config: ../configs/coarse_ambiguity.yaml
delta: 1
