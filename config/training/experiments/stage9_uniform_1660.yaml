# Experiment, not shipped: the control for stage9_small_shifts.yaml. A ninth stage at 192 px (whole frame),
# 500 steps from the shipped eighth stage (through its float16 export) on hard negatives from 90 fresh training
# rooms with 60 views each (rooms 1660-1749, the set stage9_window50.yaml used), drawn uniformly. On 100 val
# rooms 64.9 % retrieval (shipped: 65.7), on test 66.0 (65.2) (docs/encoders.md).
base: ../scene/08_poses60.yaml
seed: 10
hard_negatives: data/train_triplets_1660_1749_p60.npz
init_from: csr_ros/model/weights/scene.pt
steps: 500
