# Run A2 of issue 22 part 2: a second stage of run A (lite0_imagenet.yaml), the shipped second stage's recipe.
# As config/training/shared/scene_colour_rooms4_long.yaml continues scene_colour_rooms4.yaml: 1,800 more
# steps (seed 1, fresh queues, the same batches) from run A's weights, encoder `sharedlite0c`. The ImageNet
# trunk arrives with those weights (init_from), so pretrained_trunk is off here.
base: ../shared/scene_colour_rooms4_long.yaml
encoder: sharedlite0c
init_from: runs/pretrained/lite0_imagenet/encoder.pt
