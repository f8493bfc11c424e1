# Experiment, not shipped: the plain seventh stage (2,000 steps from the six-stage encoder on hard negatives
# from rooms 1300-1479) with random crops of 40-100 % of each frame that keep the pair in view. It cut the
# gap between training views and new views from 16 points to 3-4; retrieval on new rooms stayed within noise
# (docs/encoders.md). crop_min_scale 0.6 gave the same.
base: ../scene/06_fresh_rooms.yaml
seed: 7
steps: 2000
warmup_steps: 20
checkpoint_every: 250
hard_negatives: data/train_triplets_1300_1479_mq.npz
init_from: runs/scene/06_fresh_rooms/encoder_half.pt
crop_min_scale: 0.4
