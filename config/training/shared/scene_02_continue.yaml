# The shared-trunk scene encoder's second stage: shared/scene.yaml again from its checkpoint (init_from) at
# lr 0.01, 600 steps, new seed (docs/encoders.md#the-shared-trunk-encoder-training). Not shipped.
base: scene.yaml
steps: 600
lr: 0.01
warmup_steps: 20
seed: 1
init_from: runs/shared/scene/encoder.pt
