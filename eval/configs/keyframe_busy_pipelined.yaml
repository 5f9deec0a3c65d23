# eval/configs/pipelined.yaml with local mapping counted busy for the frame after each keyframe: only
# urgent keyframes (max frames, too few tracks) are inserted then (docs/vo.md "Keyframes"); the
# decision's reference is the default's ("last").
#   momentba eval eval/experiments/keyframe_choice_busy_pipelined.yaml --out eval_out/keyframe_choice_busy_pipelined --workers 1 --repeats 1
mapping:
  keyframe_busy_frames: 1
  pipelined_ba: true
  ba_worker: process
