# The learned front-end with the network trained with real handheld frames (frontend/learned.py
# PACKAGED_WEIGHTS; docs/frontend-and-training.md "Trained with real frames"), the VO defaults otherwise:
#   python benchmarks/bench_vo.py ../shared/data/tartanair_hospital_P000 --frontend learned --config default eval/configs/learned_handheld.yaml
frontend:
  options:
    weights: handheld
