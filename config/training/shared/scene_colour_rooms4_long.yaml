# Shipped: the second of the three stages of the shipped scene.pt (make weights).
# A second stage of scene_colour_rooms4.yaml: 1,800 more steps from its weights (fresh queues), the same
# batches. docs/encoders.md has the run and its numbers.
base: scene_colour_rooms4.yaml
steps: 1800
seed: 1
init_from: runs/shared/scene_colour_rooms4/encoder.pt
