"""Torch-free builders and readers of the simulator's npz sets: the encoders' training set (`training_set`,
its positive groups in `groups`) and the held-out `retrieval`, `probes` and `object_matching` sets (VAL/TEST
rooms only; shared rendering and command line in `views`), all written and read through `npz`."""
