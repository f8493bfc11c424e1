# Run A3 of issue 22 part 2: the third stage of run A (lite0_imagenet.yaml, then lite0_imagenet_long.yaml), the
# shipped third stage's recipe: as config/training/shared/scene_colour_rooms4_03_80rooms.yaml continues
# scene_colour_rooms4_long.yaml, 3,000 more steps (seed 2) on the 80-room training set, encoder `sharedlite0c`.
base: ../shared/scene_colour_rooms4_03_80rooms.yaml
encoder: sharedlite0c
init_from: runs/pretrained/lite0_imagenet_long/encoder.pt
