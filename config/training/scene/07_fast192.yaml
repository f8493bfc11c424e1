# Seventh stage of the shipped scene encoder: the six-stage encoder (config/training/scene/06_fresh_rooms.yaml, through
# its float16 export) fine-tuned at 192 px (encoder "fast192": the same network, 2.25x the pixels; the
# backbone is average-pooled, so the 128-px weights carry over) for 1,000 steps on hard negatives from 180
# training rooms no earlier stage saw (1300-1479, with moved queries). On 100 val rooms it took retrieval from
# 61.9 to 64.6 % (docs/encoders.md).
base: 06_fresh_rooms.yaml
encoder: fast192
seed: 7
steps: 1000
warmup_steps: 20
checkpoint_every: 250
hard_negatives: data/train_triplets_1300_1479_mq.npz
init_from: runs/scene/06_fresh_rooms/encoder_half.pt
