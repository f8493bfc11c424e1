# MoCo v2 training of the scene encoder (nodes and edges). Options: csr_ros.model.moco.TrainConfig.
encoder: fast          # 128 px, ResNet-18 at half width (see csr_ros.model.encoder CONFIGS)
kind: scene
steps: 6000
batch_size: 64
lr: 0.03               # the official code's effective value
momentum: 0.9
weight_decay: 0.0001
temperature: 0.07
key_momentum: 0.999
queue_size: 1024       # per queue (nodes, edges), as in the paper
warmup_steps: 100
seed: 0
bf16: true
device: auto
log_every: 50
checkpoint_every: 250
# Draw each batch's pairs from 4 rooms, so the queue holds hard negatives (the same rooms' other pairs and
# configurations). Test retrieval after 1,750 steps: 52.1 % with it, 48.3 % without (random init 45.1 %).
rooms_per_batch: 4
