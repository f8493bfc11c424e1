"""Torch-free builders and readers of the simulator's npz sets: the encoders' training set and the held-out
retrieval, probe and object-matching sets (VAL/TEST rooms only)."""
