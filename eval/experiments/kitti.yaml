# KITTI odometry 00-10 (the sequences with ground truth): <root>/sequences/NN/image_0, calib.txt,
# <root>/poses/NN.txt. The covariance ablation on 01 03 05 07 09 is kitti_ablation.yaml.
#   export KITTI_ROOT=/data/kitti/dataset   # or: --root /data/kitti/dataset
#   momentba eval eval/experiments/kitti.yaml --out eval_out/kitti --workers 2 [--dry-run]
root: $KITTI_ROOT
sequences:
  - {path: sequences/00, name: K00}
  - {path: sequences/01, name: K01}
  - {path: sequences/02, name: K02}
  - {path: sequences/03, name: K03}
  - {path: sequences/04, name: K04}
  - {path: sequences/05, name: K05}
  - {path: sequences/06, name: K06}
  - {path: sequences/07, name: K07}
  - {path: sequences/08, name: K08}
  - {path: sequences/09, name: K09}
  - {path: sequences/10, name: K10}
frontends: [learned, ncc, orb]
covariances: [constant, anisotropic]
references: [opencv]
vo_config: ../configs/default.yaml
repeats: 3
delta: 1
tables: [paper]
