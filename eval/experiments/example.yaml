# momentba eval eval/experiments/example.yaml --out eval_out/example
# An experiment: every sequence x front-end x covariance mode is one run of `momentba run`.
# Relative paths are taken from this file's folder; unknown keys are an error.
sequences:                       # path: dataset folder or synthetic:SCENE[:frames[:seed]]; name: for tables
  - {path: "synthetic:hospital:60:0", name: synthetic hospital}
  - {path: "synthetic:room:60:0", name: synthetic room}
frontends: [ncc]                 # any of ncc, learned, orb (orb runs once: its weights are fixed)
covariances: [constant, anisotropic]   # any of constant, isotropic, anisotropic, structure
vo_config:                       # a VO config file (e.g. default.yaml) or its sections inline
  frontend: {num_features: 300}
max_frames: null                 # at most N frames per sequence (null: all)
delta: 1                         # RPE frame distance
