# The separable network (NetworkConfig.separable: depthwise 3x3 + pointwise 1x1 for the 3x3 layers that
# keep their width), trained from scratch with the shipped network's recipe (the TrainConfig defaults,
# 2400 steps, synthetic renders and procedural warps only), so that the two differ in the architecture only:
#   nice -n 10 momentba train descriptors --out /tmp/separable --config eval/training/separable.yaml --steps 2400
# then compare on held-out real pairs and synthetic scenes (never on KITTI / TartanAir):
#   .venv/bin/python eval/real_pair_calibration.py --pairs 40 --weights /tmp/separable --trackers learned
network:
  c1: 8
  c2: 16
  c4: 32
  desc_dim: 16
  separable: true
