# The default VO settings with the ORB-SLAM keyframe decision without keyframe culling (docs/vo.md
# "Keyframes"): the tracked-point ratio against the covisible reference keyframe's points seen by
# >= 3 keyframes, an urgent keyframe when fewer than 0.25 of them are tracked.
#   momentba eval eval/experiments/keyframe_choice_covisible.yaml --out eval_out/keyframe_choice_covisible --workers 1 --repeats 1
mapping:
  keyframe_reference: covisible
  keyframe_reference_observations: 3
  keyframe_weak_ratio: 0.25
