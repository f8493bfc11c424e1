# Second stage of the shipped scene encoder: 3,000 more steps from the first stage (config/training/scene/01_base.yaml),
# at lr 0.01, cosine, fresh queues. Mean loss 5.0 -> 3.9; val tracking ARI 0.290 -> 0.337,
# the first change detection above zero with the inferred matching (val F1 0.11); retrieval and probes unchanged.
# Options: csr_ros.training.moco.TrainConfig.
encoder: fast          # 128 px, ResNet-18 at half width (see csr_ros.model.encoder CONFIGS)
kind: scene
steps: 3000
batch_size: 64
lr: 0.01               # a third of stage 1's 0.03: this continues a trained encoder
momentum: 0.9
weight_decay: 0.0001
temperature: 0.07
key_momentum: 0.999
queue_size: 1024       # per queue (nodes, edges), as in the paper
warmup_steps: 50
seed: 2                # another seed than stage 1, so the batches differ
bf16: auto  # bf16 autocast where the hardware has it (AMX or AVX512-BF16 CPUs, CUDA); fp32 elsewhere
device: auto
log_every: 50
checkpoint_every: 250
# Draw each batch's pairs from 4 rooms, so the queue holds hard negatives (the same rooms' other pairs and
# configurations). Test retrieval after 1,750 steps: 52.1 % with it, 48.3 % without (random init 45.1 %).
rooms_per_batch: 4
# Half of each batch as 8 frame pairs (every shared object of two views), scored against the batch's other
# keys too: the negatives are then the other objects of the same image, which is the graph builder's choice.
frame_pairs_per_batch: 8
in_batch_negatives: true
init_from: runs/scene/01_base/encoder.pt
