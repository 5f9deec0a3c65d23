# The coarse levels' ambiguity covariance with weight 0.25 (TrackerOptions.coarse_ambiguity, off by default;
# frontend/coarse_ambiguity.py; docs/covariance.md "A wrong coarse choice"), the VO defaults otherwise:
#   momentba eval eval/experiments/coarse_ambiguity_choice.yaml --out eval_out/coarse_ambiguity_choice --workers 2
frontend:
  options:
    coarse_ambiguity: 0.25
