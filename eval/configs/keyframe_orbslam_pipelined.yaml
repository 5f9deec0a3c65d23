# keyframe_orbslam.yaml with the local BA pipelined (mapping.pipelined_ba) and local mapping counted
# busy for the frame after each keyframe (only urgent keyframes then: docs/vo.md "Keyframes").
#   momentba eval eval/experiments/keyframe_choice_orbslam_pipelined.yaml --out eval_out/keyframe_choice_orbslam_pipelined --workers 1 --repeats 1
mapping:
  keyframe_reference: covisible
  keyframe_reference_observations: 3
  keyframe_weak_ratio: 0.25
  keyframe_cull_redundancy: 0.9
  keyframe_cull_observers: 3
  keyframe_busy_frames: 1
  pipelined_ba: true
  ba_worker: process
