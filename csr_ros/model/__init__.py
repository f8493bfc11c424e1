"""Torch side of csr_ros: the CSR pair encoder, its checkpoints and the per-frame inference API.

`encoder` holds the model (a 5-channel ResNet-18 with the MoCo MLP head, in plain torch) and the input
builder, `shared_trunk` the shared-trunk encoder (one backbone pass per frame, issue 22), `checkpoint` the
weights-only file format, `inference` the `FrameEncoder` that turns one image and
its boxes into the node, edge and object features of a local graph.
"""
