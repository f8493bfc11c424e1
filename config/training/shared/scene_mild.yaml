# The ablation of scene_colour.yaml: its batches and mild colour jitter with the plain shared trunk
# (`shared32`, no fine or colour terms per box), from random init (issue 22, part 2). docs/encoders.md has the
# run and its numbers.
base: scene.yaml
encoder: shared32
steps: 600
pairs_per_frame: 12
augment:
  brightness: 0.3
  contrast: 0.3
  saturation: 0.1
  hue: 0.02
  grayscale_p: 0.0
