# The learned front-end with the shipped separable network (frontend/learned.py PACKAGED_WEIGHTS;
# docs/frontend-and-training.md "A faster network"), the VO defaults otherwise:
#   python benchmarks/bench_vo.py ../shared/data/tartanair_hospital_P000 --frontend learned --config default eval/configs/learned_separable.yaml
frontend:
  options:
    weights: separable
