# The synthetic suite (synthetic_suite.yaml: seeds 2 and 3, held out from the keyframe choice on seeds 0
# and 1) with eval/configs/keyframe_orbslam_pipelined.yaml, anisotropic (docs/vo.md "Keyframes")
#   momentba eval eval/experiments/keyframe_suite_orbslam_pipelined.yaml --out eval_out/keyframe_suite_orbslam_pipelined --workers 1 --repeats 1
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
covariances: [anisotropic]
vo_config: ../configs/keyframe_orbslam_pipelined.yaml
delta: 1
