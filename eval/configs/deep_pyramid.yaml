# The default VO settings with a deeper, narrower search pyramid for the similarity trackers:
# 4 levels x +-8 px per coarse level (reaches the 64 px shifts the default 3 x 12 loses; 30 % less
# coarse work). Measured in docs/experiments.md "A deeper search pyramid": TartanAir P000 anisotropic r_rel
# ncc 0.198 -> 0.062, learned 0.085 -> 0.076 deg/frame; mixed on synthetic scenes. Not the default yet.
#   momentba run SEQUENCE --out DIR --config eval/configs/deep_pyramid.yaml [--frontend learned]
frontend:
  options: {levels: 4, coarse_radius: 8}
