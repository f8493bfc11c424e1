# Fourth stage of the shipped scene encoder: 3,000 more steps from the third stage
# (config/training/scene/03_hard.yaml) with three times as many training triplets (360 training rooms instead of 120)
# and half of each batch a hard-negative query. On val rooms (never test) this stage took retrieval from 54.7
# to 59.5 % and tracking ARI (each at its best match threshold) from 0.381 to 0.419.
# It states only what differs from its base (csr_ros.training.moco.TrainConfig for every option).
base: 03_hard.yaml
seed: 4
hard_negatives: data/train_triplets_360.npz
hard_negatives_per_batch: 32
init_from: runs/scene/03_hard/encoder.pt
