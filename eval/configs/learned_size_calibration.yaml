# The learned front-end with the VO-side covariance calibration that was its default before (frontend.calibration:
# size^0.30, axis ratio kept, the median match weighing like 0.44 px²; vo/config.py CALIBRATION, docs/experiments.md
# "The VO-side calibration"), the VO defaults otherwise:
#   momentba eval eval/experiments/size_calibration_suite.yaml --out eval_out/size_calibration_suite --workers 2
frontend:
  calibration: {magnitude_exponent: 0.30, anisotropy_exponent: 1.00, reference_px2: 0.44}
