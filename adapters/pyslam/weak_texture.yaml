# Settings for pyslam runs on weakly textured, wide-angle clips (e.g. TartanAir, f = 320 px):
#   python -m adapters.pyslam.run --dataset DIR --frontend ncc --config adapters/pyslam/weak_texture.yaml --out OUT
# pyslam's initializer accepts an essential-matrix inlier only within 0.0004 normalised units
# (kRansacThresholdNormalized, a constant of pyslam/slam/initializer.py, not a setting): 0.128 px at
# f = 320 px (0.28 px on KITTI), below the accuracy of any keypoint there, so only ~10-20 % of the
# correct matches count and 150 triangulated points are out of reach. See adapters/pyslam/README.md.
GLOBAL_PARAMETERS:                        # pyslam's own Parameters (pyslam/config_parameters.py)
  kInitializerNumMinTriangulatedPoints: 50  # pyslam: 150 (100 after 10 failures); 50 = MomentBA's own VO (initializer.min_triangulated)
  kInitializerUseCellCoverageCheck: False   # pyslam drops this 3x3-cell check itself after 10 failures
  kInitializerUseMinFrameDistanceCheck: False  # allow consecutive frames, as MomentBA's own VO does
TRACKER_OPTIONS:                          # MomentBA detector floors (TrackerOptions), ncc / learned only
  min_texture: 1.0e-5                     # default 1e-4: Shi-Tomasi floor; blank walls gave ~330 of 2000 keypoints
  rel_threshold: 1.0e-4                   # default 0.002 of the score map's maximum
  fill_texture: 1.0e-5                    # grid cells without a keypoint filled from Shi-Tomasi maxima above this
