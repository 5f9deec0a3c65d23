# The default VO settings with ORB-SLAM's keyframe policy (docs/vo.md "Keyframes", vo/config.py
# MappingConfig): the tracked-point ratio against the covisible reference keyframe's points seen by
# >= 3 keyframes, an urgent keyframe when fewer than 0.25 of them are tracked, and redundant keyframes
# (90 % of their points seen by >= 3 other keyframes) culled after each local BA.
#   momentba eval eval/experiments/keyframe_choice_orbslam.yaml --out eval_out/keyframe_choice_orbslam --workers 1 --repeats 1
mapping:
  keyframe_reference: covisible
  keyframe_reference_observations: 3
  keyframe_weak_ratio: 0.25
  keyframe_cull_redundancy: 0.9
  keyframe_cull_observers: 3
