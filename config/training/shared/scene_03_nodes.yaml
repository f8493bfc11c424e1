# An experiment on the shared-trunk scene encoder: a third stage from the second (init_from) with node-heavy
# batches (at most 6 pairs per frame pair: every shared object first, so mostly nodes), for the view
# invariance that within-trajectory matching needs (docs/encoders.md#the-shared-trunk-encoder-training).
# Not shipped.
base: scene.yaml
steps: 400
lr: 0.01
warmup_steps: 20
seed: 2
pairs_per_frame: 6
init_from: runs/shared/scene_02/encoder.pt
