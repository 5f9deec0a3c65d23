# The default network trained from scratch with the shipped recipe (the TrainConfig defaults, 2400 steps)
# plus real frames: 30 % of the pairs are homography pairs of the handheld training block (train/handheld.py:
# random crops, two random homographies, motion blur, photometric augmentation; frames 0-383 only):
#   nice -n 10 momentba train descriptors --out /tmp/real_scratch --config eval/training/real_scratch.yaml --steps 2400
# then compare on the held-out block and synthetic scenes (never on KITTI / TartanAir):
#   .venv/bin/python eval/real_pair_calibration.py --pairs 40 --weights /tmp/real_scratch --trackers learned
real_images: ../shared/data/handheld_unlabelled/images
real_fraction: 0.3
