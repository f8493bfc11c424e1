# Experiment, not shipped: a ninth stage, 1,000 more steps at 192 px from the shipped eighth
# (config/training/scene/08_poses60.yaml) on hard negatives from 180 more fresh training rooms with 60 views each
# (1660-1839: build_retrieval_set --split train --first-seed 1660 --rooms 180 --per-room 40 --seed 10
# --poses 60 --out data/train_triplets_1660_1839_p60.npz; 7,182 triplets, 141 MB, 34 min). On 100 val rooms
# 65.8 % retrieval (stage 8: 65.7), on test 63.6 (65.1): at 192 px, too, fresh rooms stop paying after two
# stages (docs/encoders.md).
base: ../scene/08_poses60.yaml
seed: 10
hard_negatives: data/train_triplets_1660_1839_p60.npz
init_from: runs/scene/08_poses60/encoder.pt
