# MoCo v2 training of the object encoder (the same instance across room configurations).
# It starts from the five-stage scene encoder (init_from, its float16 export: the shipped scene.pt of that
# encoder), whose node features already tell a room's objects apart. Chosen on val object matching
# (build_object_set, 20 val rooms): walkthrough vs unshuffle 56.2 % (moved objects 36.4 %), across
# configurations 39.1 %; 3,000 steps instead of 1,500 gave 51.7 % (22.7 %) and 40.0 %. The encoder shipped
# before (500 steps at lr 0.003 from the first scene stage) had 34.5 % (18.2 %) and 20.7 %. From random init,
# 800 steps at lr 0.03 collapsed (every output identical, loss at chance).
encoder: fast
kind: object
steps: 1500
batch_size: 64
lr: 0.01
momentum: 0.9
weight_decay: 0.0001
temperature: 0.07
key_momentum: 0.99
queue_size: 4096       # the official code uses 65536 on a far larger data set
warmup_steps: 50
seed: 1
bf16: auto  # bf16 autocast where the hardware has it (AMX or AVX512-BF16 CPUs, CUDA); fp32 elsewhere
device: auto
log_every: 50
checkpoint_every: 250
# 16 frame pairs across two configurations per batch, with in-batch negatives (the other objects of the
# other configuration's view): the change detector's matching problem.
frame_pairs_per_batch: 16
in_batch_negatives: true
init_from: runs/scene/05_hard_fresh/encoder_half.pt
