# A fourth stage of the shared-trunk colour encoder: 2,000 more steps from scene_colour_rooms4_03_80rooms.yaml's
# weights on the 80-room training set (fresh queues), the same batches. docs/encoders.md has the run.
base: scene_colour_rooms4.yaml
steps: 2000
seed: 3
init_from: runs/shared/scene_colour_rooms4_03_80rooms/encoder.pt
