# Shipped: the first of the three stages of the shipped scene.pt (make weights).
# scene_colour.yaml with 4 of a step's 8 frame pairs at a time from one room and configuration
# (frame_pairs_per_scene), so a node's in-batch negatives are mostly its room's other objects seen from
# other poses: the look-alikes within-trajectory matching must tell apart. docs/encoders.md has the run.
base: scene_colour.yaml
frame_pairs_per_scene: 4
