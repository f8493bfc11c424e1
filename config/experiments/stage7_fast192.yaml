# Experiment, not shipped: the shipped scene encoder (six stages at 128 px) fine-tuned at 192 px
# (encoder "fast192": the same network, 2.25x the pixels) for 1,000 steps on hard negatives from 180 fresh
# training rooms. On 100 val rooms it took retrieval from 61.9 to 64.6 % (README, Encoders). Run from the
# repository root: train_encoder --config config/experiments/stage7_fast192.yaml --data data/train.npz
# --out runs/exp_fast192/stage7
base: ../train_scene_stage6.yaml
encoder: fast192
seed: 7
steps: 1000
warmup_steps: 20
checkpoint_every: 250
hard_negatives: data/train_triplets_1300_1479_mq.npz
init_from: csr_ros/model/weights/scene.pt
