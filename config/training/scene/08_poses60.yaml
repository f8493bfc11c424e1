# Eighth and last stage of the shipped scene encoder: 1,000 more steps at 192 px from the seventh, on hard
# negatives from 180 more fresh training rooms with 60 views each (1480-1659). On 100 val rooms 65.7 %
# retrieval, on test 65.1 (the six-stage encoder: 61.9 and 62.4; docs/encoders.md).
base: 07_fast192.yaml
seed: 9
hard_negatives: data/train_triplets_1480_1659_p60.npz
init_from: runs/scene/07_fast192/encoder.pt
