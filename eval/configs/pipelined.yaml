# The default VO settings with the local BA pipelined (mapping.pipelined_ba, vo/config.py): each
# keyframe's BA is solved in a worker process while the next frame is tracked.
#   python benchmarks/bench_vo.py --config default eval/configs/pipelined.yaml
#   momentba eval eval/experiments/pipelined_shared_clips_on.yaml --out eval_out/pipelined_shared_clips_on --workers 2
mapping:
  pipelined_ba: true
  ba_worker: process
