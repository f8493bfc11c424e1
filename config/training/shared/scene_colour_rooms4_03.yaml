# A third stage of the shared-trunk colour encoder: 3,000 more steps from scene_colour_rooms4_long.yaml's
# weights (fresh queues), the same batches. docs/encoders.md has the run and its numbers.
base: scene_colour_rooms4.yaml
steps: 3000
seed: 2
init_from: runs/shared/scene_colour_rooms4_long/encoder.pt
