# The paper's KITTI covariance ablation: constant / isotropic / anisotropic weights with the learned
# tracker on KITTI 01 03 05 07 09; a t_rel and an r_rel table (rows: covariance mode, columns: K01 ...
# K09, Avg) and the anisotropic-vs-constant change with its paired bootstrap interval.
#   export KITTI_ROOT=/data/kitti/dataset   # or: --root /data/kitti/dataset
#   momentba eval eval/experiments/kitti_ablation.yaml --out eval_out/kitti_ablation --workers 2 [--dry-run]
root: $KITTI_ROOT
sequences:
  - {path: sequences/01, name: K01}
  - {path: sequences/03, name: K03}
  - {path: sequences/05, name: K05}
  - {path: sequences/07, name: K07}
  - {path: sequences/09, name: K09}
frontends: [learned]
covariances: [constant, isotropic, anisotropic]
vo_config: ../configs/default.yaml
repeats: 3
delta: 1
tables: [ablation]
