# Fifth stage of the shipped scene encoder: 3,000 more steps from the fourth stage
# (config/training/scene/04_hard_more.yaml, through its float16 export, as the shipped run did) with hard negatives
# from 360 training rooms the earlier stages never saw (360-719). On val rooms (never test) it took retrieval
# from 59.5 to 62.1 % and tracking ARI on 18 val episodes (each at its best match threshold) from 0.356 to 0.390.
# It states only what differs from its base (csr_ros.training.moco.TrainConfig for every option).
base: 04_hard_more.yaml
seed: 5
hard_negatives: data/train_triplets_360_719.npz
init_from: runs/scene/04_hard_more/encoder_half.pt
