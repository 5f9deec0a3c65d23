# Choosing TrackerOptions.coarse_ambiguity (docs/covariance.md "A wrong coarse choice"): every scene of the
# renderer with seeds 0 and 1 (the synthetic suite's seeds 2 and 3 stay held out), 60 frames, coarse_ambiguity 0 (off for both kinds)
#   momentba eval eval/experiments/coarse_ambiguity_choice_off.yaml --out eval_out/coarse_ambiguity_choice_off --workers 2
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
frontends: [learned, ncc]
covariances: [anisotropic]
vo_config: ../configs/coarse_ambiguity_off.yaml
delta: 1
