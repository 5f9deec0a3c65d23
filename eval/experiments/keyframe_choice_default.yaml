# Choosing the keyframe policy (docs/vo.md "Keyframes"): every scene of the renderer with seeds 0 and 1
# (the synthetic suite's seeds 2 and 3 stay held out), 60 frames, ncc, anisotropic (learned is checked on the held-out suite);
# the default settings, beside keyframe_choice_orbslam.yaml and keyframe_choice_orbslam_pipelined.yaml
#   momentba eval eval/experiments/keyframe_choice_default.yaml --out eval_out/keyframe_choice_default --workers 1 --repeats 1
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
frontends: [ncc]
covariances: [anisotropic]
vo_config: ../configs/default.yaml
delta: 1
