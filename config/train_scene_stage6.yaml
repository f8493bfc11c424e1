# Sixth and last stage of the shipped scene encoder: 3,000 more steps from the fifth (config/train_scene_hard_fresh.yaml,
# through its float16 export, which is the shipped scene.pt of the five-stage encoder) with hard negatives from
# 360 more training rooms that no earlier stage saw (720-1079). Each fresh set of rooms has helped so far
# (stage 3 overfitted its 120 rooms; stages 4 and 5 on new rooms kept improving on val).
# It states only what differs from its base (csr_ros.model.moco.TrainConfig for every option).
base: train_scene_hard_fresh.yaml
seed: 6
hard_negatives: data/train_triplets_720_1079.npz
init_from: runs/scene_hard_fresh/encoder_half.pt
