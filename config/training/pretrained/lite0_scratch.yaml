# Run B of issue 22 part 2: run A (lite0_imagenet.yaml) with the EfficientNet-Lite0 trunk from random init.
# The comparison for the ImageNet init: the same recipe as config/training/shared/scene_colour_rooms4.yaml,
# encoder `sharedlite0c` (csr_ros/model/shared_trunk_lite.py), kaiming-initialised like every other trunk here.
base: ../shared/scene_colour_rooms4.yaml
encoder: sharedlite0c
