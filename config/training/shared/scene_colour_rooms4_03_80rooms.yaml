# Shipped: the third and last stage of the shipped scene.pt (make weights).
# scene_colour_rooms4_03.yaml on twice the rooms: 3,000 more steps from scene_colour_rooms4_long.yaml's
# weights on an 80-room training set (`build_dataset --rooms 80 --out data/train_80.npz --min-box-fraction
# 0.004`). docs/encoders.md has the run and its numbers.
base: scene_colour_rooms4_03.yaml
