# Sixth and last stage of the shipped scene encoder: 3,000 more steps from the fifth
# (config/training/scene/05_hard_fresh.yaml, through its float16 export, the shipped scene.pt of the five-stage
# encoder) with hard negatives from 360 more training rooms that no earlier stage saw (720-1079). On val rooms
# (never test) it took retrieval from 62.1 to 65.6 % with tracking ARI within noise (0.390 -> 0.381, each at
# its best match threshold, 18 val episodes); on test retrieval moved from 62.2 to 62.4 % only.
# It states only what differs from its base (csr_ros.training.moco.TrainConfig for every option).
base: 05_hard_fresh.yaml
seed: 6
hard_negatives: data/train_triplets_720_1079.npz
init_from: runs/scene/05_hard_fresh/encoder_half.pt
