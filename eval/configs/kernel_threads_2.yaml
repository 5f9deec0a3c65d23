# The default VO settings with the tracker's compiled correlation kernel on two threads
# (TrackerOptions.kernel_threads; outputs bit-identical to one thread's):
#   python benchmarks/bench_vo.py ../shared/data/tartanair_hospital_P000 --frontend ncc learned --config default eval/configs/kernel_threads_2.yaml
frontend:
  options:
    kernel_threads: 2
