# The default VO settings with each frame read and prepared in line (frontend.prepare_ahead: 0,
# vo/frame_source.py), as before the runner read ahead: the baseline of the read-ahead's speed-up.
#   python benchmarks/bench_vo.py --config eval/configs/prepare_in_line.yaml default
frontend:
  prepare_ahead: 0
