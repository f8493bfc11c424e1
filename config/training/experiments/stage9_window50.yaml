# Experiment, not shipped: a ninth stage that sees a window of a half of the frame's side around each pair
# (encoder fast192_window50, zoomed to 192 px) instead of the whole frame: 500 steps from the shipped eighth
# stage (config/training/scene/08_poses60.yaml, through its float16 export) on hard negatives from 90 fresh training
# rooms with 60 views each (build_retrieval_set --split train --first-seed 1660 --rooms 90 --per-room 40
# --seed 10 --poses 60 --out data/train_triplets_1660_1749_p60.npz). On 100 val rooms 64.6 % retrieval
# (shipped: 65.7), on test 65.7 (65.2), and no gain at the shifts under 20 px (docs/encoders.md).
base: ../scene/08_poses60.yaml
encoder: fast192_window50
seed: 10
hard_negatives: data/train_triplets_1660_1749_p60.npz
init_from: csr_ros/model/weights/scene.pt
steps: 500
