# A quick cross-instruction-set check of the current code (docs/testing.md "Cross-CPU spread"): the
# anisotropic cells of the real clips and the most sensitive synthetic sequence, seed 0. Run it once
# with this CPU's own paths and once under other settings, then compare with eval/isa_spread.py:
#   momentba eval eval/experiments/isa_check.yaml --out eval_out/isa/default/check --workers 2
#   ONEDNN_MAX_CPU_ISA=SSE41 ATEN_CPU_CAPABILITY=default MKL_ENABLE_INSTRUCTIONS=SSE4_2 MOMENTBA_FASTPATH_ISA=sse2 \
#     momentba eval eval/experiments/isa_check.yaml --out eval_out/isa/sse/check --workers 2
#   python eval/isa_spread.py --run default=eval_out/isa/default/check --run sse=eval_out/isa/sse/check
sequences:
  - {path: ../../../shared/data/kitti_odometry, name: KITTI S1}
  - {path: ../../../shared/data/tartanair_hospital_P000, name: TartanAir P000}
  - {path: "synthetic:hospital:60:2"}
frontends: [ncc, learned]
covariances: [anisotropic]
repeats: 1
vo_config: ../configs/default.yaml
delta: 1
