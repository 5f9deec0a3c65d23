# The default VO settings with each frame read and prepared in line (frontend.prepare_ahead: 0,
# vo/frame_source.py): the learned front-end's default before its frames were prepared ahead, the
# baseline of that speed-up (ncc's default is in line already).
#   python benchmarks/bench_vo.py ../shared/data/tartanair_hospital_P000 --frontend learned --config eval/configs/prepare_in_line.yaml default
frontend:
  prepare_ahead: 0
