# MoCo v2 training of the shared-trunk scene encoder (`shared32`: one ResNet-18 width-32 trunk pass per frame,
# every box pair pooled from its map; csr_ros/model/shared_trunk.py), from random init (issue 22, part 2).
# The objective is the per-pair encoders' (config/training/scene/): node and edge queues, in-batch negatives,
# hard-negative triplets; only the batches differ. Each step is 8 frame pairs, two poses of one room and
# configuration (the same objects seen from two points of one trajectory), with every object the two views
# share as a node positive and edges of shared objects up to 24 pairs per frame pair; all pairs of a frame come
# from one trunk pass. docs/encoders.md has the run and its numbers. Not shipped.
encoder: shared32
kind: scene
steps: 600
batch_size: 64         # frame-grouped: only has to exceed hard_negatives_per_batch
lr: 0.03
momentum: 0.9
weight_decay: 0.0001
temperature: 0.07
key_momentum: 0.99     # a short run: the key encoder must follow faster than MoCo's 0.999
queue_size: 4096       # per queue: a step enqueues 100-200 keys, mostly edges
warmup_steps: 50
seed: 0
bf16: auto
device: auto
log_every: 20
checkpoint_every: 100
frame_pairs_per_batch: 8
pairs_per_frame: 24
in_batch_negatives: true
# 4 training triplets per step (query, positive, hard negative: three more frames each), scored against their
# own hard negative as one more logit.
hard_negatives: data/train_triplets_60.npz
hard_negatives_per_batch: 4
