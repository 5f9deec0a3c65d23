# The coarse levels' ambiguity covariance added to each match's covariance, weight 1 (the mixture second moment itself)
# (TrackerOptions.coarse_ambiguity, frontend/coarse_ambiguity.py; docs/covariance.md "A wrong coarse choice"),
# the VO defaults otherwise:
#   momentba eval eval/experiments/coarse_ambiguity_choice_full.yaml --out eval_out/coarse_ambiguity_choice_full --workers 2
frontend:
  options:
    coarse_ambiguity: 1.0
