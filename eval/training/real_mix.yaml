# Fine-tuning recipe for the learned tracker on real textures + renders, with the calibrating moment NLL
# (momentba_plugin/train/descriptors.py). Paths are relative to the repository root; run from there:
#   nice -n 10 momentba train descriptors --out /tmp/candidate --config eval/training/real_mix.yaml --steps N
# then compare against the shipped weights on held-out real pairs (never on KITTI / TartanAir):
#   .venv/bin/python eval/real_pair_calibration.py --weights /tmp/candidate --json /tmp/candidate/real_pairs.json
init_weights: momentba_plugin/weights       # start from the shipped network
tau_cov_init: null                          # ... and from its tau
tau_from: nll                               # ship the tau the NLL fitted
tau_init: 0.028                             # the classifier's tau_train where the shipped run ended (its training_log.txt)
real_images: ../shared/data/handheld_unlabelled/images   # training block only (train/handheld.py)
real_fraction: 0.5                          # half the pairs real frames + homography, blur, photometric
pair_fraction: 0.5                          # of the rest: half render pairs (depth + poses), half warps
nll_weight: 0.5
lr: 5.0e-4                                  # fine-tuning: a quarter of the from-scratch rate
lr_covariance: 2.0e-2
checkpoint_every: 50
log_every: 10
