# Shipped: this run is object.pt (make weights).
# The object encoder of the `shared32c` architecture (object.yaml's objective: the same instance across two
# room configurations, frame-grouped, the other view's objects as in-batch negatives), from the best
# shared32c scene stage (scene_colour_rooms4_03_80rooms.yaml) on its 80 training rooms, with its mild colour
# jitter: between configurations an object keeps its colour, which is what tells look-alikes apart.
# docs/encoders.md has the run.
base: object.yaml
encoder: shared32c
augment:
  brightness: 0.3
  contrast: 0.3
  saturation: 0.1
  hue: 0.02
  grayscale_p: 0.0
init_from: runs/shared/scene_colour_rooms4_03_80rooms/encoder.pt
