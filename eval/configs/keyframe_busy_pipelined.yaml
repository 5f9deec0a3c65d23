# eval/configs/pipelined.yaml with local mapping counted busy for the frame after each keyframe: only
# urgent keyframes (max frames, too few tracks) are inserted then (docs/vo.md "Keyframes"); the
# decision's reference is the default's ("last"). Two frames are prepared ahead, on two threads: with
# the BA off the main thread the network is the longest path, and two of them share the cores the
# main thread leaves idle (docs/vo.md "Speed"; the output does not depend on it).
#   momentba eval eval/experiments/keyframe_choice_busy_pipelined.yaml --out eval_out/keyframe_choice_busy_pipelined --workers 1 --repeats 1
frontend:
  prepare_ahead: 2
mapping:
  keyframe_busy_frames: 1
  pipelined_ba: true
  ba_worker: process
