# Experiment, not shipped: 1,000 more steps at 192 px from stage7_fast192.yaml, on hard negatives from 180
# more fresh training rooms with 60 views each. On 100 val rooms 65.7 % retrieval, on test 65.1 (the shipped
# encoder: 61.9 and 62.4; README, Encoders).
base: stage7_fast192.yaml
seed: 9
hard_negatives: data/train_triplets_1480_1659_p60.npz
init_from: runs/exp_fast192/stage7/encoder.pt
