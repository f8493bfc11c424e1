# The object encoder of run A (issue 22 part 2): the shipped object encoder's recipe
# (config/training/shared/object_colour.yaml) from the last Lite0 scene stage (lite0_imagenet_80rooms.yaml),
# encoder `sharedlite0c`.
base: ../shared/object_colour.yaml
encoder: sharedlite0c
init_from: runs/pretrained/lite0_imagenet_80rooms/encoder.pt
