# MoCo v2 training of the shared-trunk scene encoder with fine and colour terms per box (`shared32c`:
# csr_ros/model/shared_trunk.py, SharedTrunkColourEncoder), from random init (issue 22, part 2). The objective
# and the frame-grouped batches are scene.yaml's; two things differ:
# - mild colour jitter: the paper's (hue 0.2, grayscale 0.2) teaches the features to ignore colour, the cue that
#   tells a room's objects apart within one trajectory, where the lighting does not change; brightness and
#   contrast stay (exposure changes between views);
# - node-heavier batches (12 pairs per frame pair: every shared object first), which helped tracking most in
#   the earlier runs.
# docs/encoders.md has the run and its numbers.
base: scene.yaml
encoder: shared32c
steps: 600
pairs_per_frame: 12
augment:
  brightness: 0.3
  contrast: 0.3
  saturation: 0.1
  hue: 0.02
  grayscale_p: 0.0
