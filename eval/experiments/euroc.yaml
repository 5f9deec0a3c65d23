# The paper's EuRoC table: the eleven MAV sequences, ASL layout (<root>/MH_01_easy/mav0/...).
#   export EUROC_ROOT=/data/euroc          # or: --root /data/euroc
#   momentba eval eval/experiments/euroc.yaml --out eval_out/euroc --workers 2 [--dry-run]
# A sequence not under the root is listed and skipped.
root: $EUROC_ROOT
sequences:
  - {path: MH_01_easy, name: MH01}
  - {path: MH_02_easy, name: MH02}
  - {path: MH_03_medium, name: MH03}
  - {path: MH_04_difficult, name: MH04}
  - {path: MH_05_difficult, name: MH05}
  - {path: V1_01_easy, name: V101}
  - {path: V1_02_medium, name: V102}
  - {path: V1_03_difficult, name: V103}
  - {path: V2_01_easy, name: V201}
  - {path: V2_02_medium, name: V202}
  - {path: V2_03_difficult, name: V203}
frontends: [learned, ncc, orb]
covariances: [constant, anisotropic]
references: [opencv]
vo_config: ../configs/default.yaml
repeats: 3
delta: 1
tables: [paper]
