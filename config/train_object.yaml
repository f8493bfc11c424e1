# MoCo v2 training of the object encoder (the same instance across room configurations).
# It starts from the scene encoder (init_from): from random init, 800 steps of this recipe at lr 0.03 collapsed
# (every output identical, loss at chance), and there was no CPU time for the long run it would need.
encoder: fast
kind: object
steps: 500
batch_size: 64
lr: 0.003
momentum: 0.9
weight_decay: 0.0001
temperature: 0.07
key_momentum: 0.99
queue_size: 4096       # the official code uses 65536 on a far larger data set
warmup_steps: 50
seed: 1
bf16: true
device: auto
log_every: 50
checkpoint_every: 250
# 16 frame pairs across two configurations per batch, with in-batch negatives (the other objects of the
# other configuration's view): the change detector's matching problem.
frame_pairs_per_batch: 16
in_batch_negatives: true
init_from: runs/scene/encoder.pt
