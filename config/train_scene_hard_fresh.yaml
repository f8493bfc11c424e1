# Fifth and last stage of the shipped scene encoder: 3,000 more steps from the fourth stage
# (config/train_scene_hard_more.yaml, through its float16 export, as the shipped run did) with hard negatives
# from 360 training rooms the earlier stages never saw (360-719). On val rooms (never test) it took retrieval
# from 59.5 to 62.1 % and tracking ARI on 18 val episodes (each at its best match threshold) from 0.356 to 0.390.
# Options: csr_ros.model.moco.TrainConfig.
encoder: fast          # 128 px, ResNet-18 at half width (see csr_ros.model.encoder CONFIGS)
kind: scene
steps: 3000
batch_size: 64
lr: 0.01
momentum: 0.9
weight_decay: 0.0001
temperature: 0.07
key_momentum: 0.999
queue_size: 1024       # per queue (nodes, edges), as in the paper
warmup_steps: 50
seed: 5
bf16: true
device: auto
log_every: 50
checkpoint_every: 250
rooms_per_batch: 4
frame_pairs_per_batch: 8
in_batch_negatives: true
hard_negatives: data/train_triplets_360_719.npz
hard_negatives_per_batch: 32
init_from: runs/scene_hard_more/encoder_half.pt
