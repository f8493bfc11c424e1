# MoCo v2 training of the shared-trunk object encoder (`shared32`), the same instance across two room
# configurations, frame-grouped (see shared/scene.yaml): 8 frame pairs per step, every object the two views
# share as a node positive, the other objects of the other view as in-batch negatives. It starts from the
# shared-trunk scene encoder (init_from), as the shipped object encoder starts from a scene stage: from random
# init the per-pair object encoder collapsed. Not trained yet (docs/encoders.md). Not shipped.
encoder: shared32
kind: object
steps: 1500
batch_size: 64
lr: 0.01
momentum: 0.9
weight_decay: 0.0001
temperature: 0.07
key_momentum: 0.99
queue_size: 4096
warmup_steps: 50
seed: 1
bf16: auto
device: auto
log_every: 20
checkpoint_every: 100
frame_pairs_per_batch: 8
pairs_per_frame: 24
in_batch_negatives: true
init_from: runs/shared/scene/encoder.pt
