# Without the coarse levels' ambiguity covariance (TrackerOptions.coarse_ambiguity 0, the default; written out
# so that the comparisons of docs/covariance.md "A wrong coarse choice" keep their meaning), the VO defaults otherwise:
#   momentba eval eval/experiments/coarse_ambiguity_choice_off.yaml --out eval_out/coarse_ambiguity_choice_off --workers 2
frontend:
  options:
    coarse_ambiguity: 0.0
