# The paper's TartanAir table: the v1 Hard trajectories of every environment the root holds
# (<root>/<env>/Hard/P0NN/image_left, pose_left.txt), named "<env> P0NN".
#   export TARTANAIR_ROOT=/data/tartanair   # or: --root /data/tartanair
#   momentba eval eval/experiments/tartanair_hard.yaml --out eval_out/tartanair_hard --workers 2 [--dry-run]
root: $TARTANAIR_ROOT
sequences:
  - {glob: "*/Hard/P0[0-9][0-9]", name: "{0} {2}"}
frontends: [learned, ncc, orb]
covariances: [constant, anisotropic]
references: [opencv]
vo_config: ../configs/default.yaml
repeats: 3
delta: 1
tables: [paper]
