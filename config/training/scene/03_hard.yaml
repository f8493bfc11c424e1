# Third stage of the shipped scene encoder: 3,000 more steps from the second stage
# (config/training/scene/02_continue.yaml) with explicit hard negatives. A quarter of each batch are training
# triplets (build_retrieval_set --split train: training rooms only): query and positive key as usual, plus the
# positive's own view re-rendered after one object of the pair moved, as one more negative. The queue's
# negatives come from other rooms and configurations, whose floor, walls and light differ, so without these
# nothing asks the encoder where an object is; change detection needs exactly that.
# Options: csr_ros.training.moco.TrainConfig.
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
seed: 3
bf16: auto  # bf16 autocast where the hardware has it (AMX or AVX512-BF16 CPUs, CUDA); fp32 elsewhere
device: auto
log_every: 50
checkpoint_every: 250
rooms_per_batch: 4
frame_pairs_per_batch: 8
in_batch_negatives: true
hard_negatives: data/train_triplets.npz
hard_negatives_per_batch: 16
init_from: runs/scene/02_continue/encoder.pt
