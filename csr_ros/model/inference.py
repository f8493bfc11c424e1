"""Per-frame inference: one image and its n boxes -> node, edge and object features of all n^2 ordered pairs.

The scene encoder sees every ordered pair (i, j) (row-major, k = i * n + j) in batches of at most
`batch_size`; i == j gives node features, i != j edge features, returned in the `edge_pairs(n)` ordering of
`csr_ros.core.local_graph`. The object encoder sees the n (i, i) inputs. The image is resized and normalised
once per input size and the box masks rasterised once per box; pairs are assembled from them. An encoder
whose config has a `pair_window` < 1 gets each pair's own zoomed window of the frame instead (`make_input`).
A shared-trunk encoder (`csr_ros.model.shared_trunk`, loaded from its checkpoint like any other) runs its
trunk once per frame and gets all pairs from the pooled map in one go (`batch_size` then does not apply).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from csr_ros.core.geometry import CameraView, Lifted
from csr_ros.core.local_graph import LocalGraph, edge_pairs
from csr_ros.model.checkpoint import load_checkpoint
from csr_ros.model.colour_signature import SIGNATURE_DIM, colour_signatures, fuse_colour
from csr_ros.model.encoder import CSREncoder, EncoderConfig, box_masks, make_input, normalize_rgb, resize_rgb
from csr_ros.model.precision import resolve_bf16
from csr_ros.model.shared_trunk import SharedTrunkEncoder, frame_inputs

__all__ = ["EncoderSource", "FrameEncoder", "FrameFeatures", "clip_boxes", "to_local_graph"]

# A checkpoint path, a CSREncoder or shared-trunk encoder (it carries its config) or (model, config).
EncoderSource = str | os.PathLike | torch.nn.Module | tuple[torch.nn.Module, EncoderConfig]


@dataclass(frozen=True)
class FrameFeatures:
    """Encoder output of one frame; float32, rows L2-normalised.

    node_features (n, L), edge_features (n*(n-1), L) in `edge_pairs(n)` order, object_features (n, Lo),
    boxes (n, 4) float32 as encoded (clipped to the image).
    """

    node_features: np.ndarray
    edge_features: np.ndarray
    object_features: np.ndarray
    boxes: np.ndarray

    @property
    def num_boxes(self) -> int:
        return int(self.boxes.shape[0])


def clip_boxes(boxes: np.ndarray | list, image_hw: tuple[int, int]) -> np.ndarray:
    """Validate (n, 4) [x_min, y_min, x_max, y_max) boxes and clip them to the image; float32 (n, 4).

    ValueError naming the first bad box: wrong shape, NaN/Inf, or no area left inside the image.
    """
    b = np.asarray(boxes, dtype=np.float64)
    if b.shape == (0,) or (b.ndim == 2 and b.shape[0] == 0 and b.shape[1] in (0, 4)):
        return np.zeros((0, 4), np.float32)
    if b.ndim != 2 or b.shape[1] != 4:
        raise ValueError(f"boxes must have shape (n, 4) [x_min, y_min, x_max, y_max], got {b.shape}")
    finite = np.isfinite(b).all(axis=1)
    if not finite.all():
        k = int(np.flatnonzero(~finite)[0])
        raise ValueError(f"box {k} {b[k].tolist()} contains NaN or Inf")
    h, w = image_hw
    c = b.copy()
    c[:, [0, 2]] = np.clip(c[:, [0, 2]], 0.0, float(w))
    c[:, [1, 3]] = np.clip(c[:, [1, 3]], 0.0, float(h))
    bad = (c[:, 2] <= c[:, 0]) | (c[:, 3] <= c[:, 1])
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"box {k} {b[k].tolist()} is degenerate: no area inside the {w}x{h} image after clipping "
            f"(clipped {c[k].tolist()}; need x_max > x_min and y_max > y_min)"
        )
    return c.astype(np.float32)


def _check_image(image: object) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy (H, W, 3) uint8 array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got dtype {image.dtype}")
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f"image must have shape (H, W, 3), got {image.shape}")
    return image


def _resolve(
    source: EncoderSource, device: torch.device, what: str
) -> tuple[CSREncoder | SharedTrunkEncoder, EncoderConfig]:
    if isinstance(source, str | os.PathLike):
        model, config, _ = load_checkpoint(source, device=device)
        return model, config
    if isinstance(source, tuple):
        if len(source) != 2 or not isinstance(source[1], EncoderConfig):
            raise TypeError(f"{what}: expected (model, EncoderConfig), got {source!r}")
        model, config = source
        own = getattr(model, "config", None)
        if isinstance(own, EncoderConfig) and own != config:
            raise ValueError(f"{what}: model was built with config {own}, not {config}")
    elif isinstance(source, CSREncoder | SharedTrunkEncoder):
        model, config = source, source.config
    else:
        raise TypeError(f"{what}: expected a checkpoint path, an encoder module or (model, config)")
    if config.in_channels != 5:
        raise ValueError(f"{what}: config {config.name!r} has in_channels={config.in_channels}, need 5")
    return model, config


class FrameEncoder:
    """Scene + object encoders behind `encode_frame(image, boxes)`.

    The models are put in eval mode and moved to `device` in place (with channels_last when bf16 is on, or
    when `channels_last=True`). bf16=True runs under bf16 autocast; "auto" does where it is fast (CUDA, or a
    CPU with AMX or AVX512-BF16: `csr_ros.model.precision`), fp32 elsewhere; outputs stay float32 and
    unit-norm either way. fp32 results are deterministic: the same input gives bitwise the same
    output.

    colour_weight w > 0 appends each box's colour signature to its object feature, weighted
    (`csr_ros.model.colour_signature`: an object cosine becomes (1 - w) cos(learned) + w cos(colour));
    0 leaves the object encoder's features as they are (the paper's). node_colour_weight does the same for
    the node features (scene encoder), which M_CSR matches within a trajectory; the edge features get as many
    zero columns (their cosines unchanged: a local graph's nodes and edges have one width). 0 by default:
    the paper's node features.
    """

    def __init__(
        self,
        scene: EncoderSource,
        objects: EncoderSource,
        device: str | torch.device = "cpu",
        batch_size: int = 100,
        bf16: bool | str = False,
        channels_last: bool | None = None,
        colour_weight: float = 0.0,
        node_colour_weight: float = 0.0,
    ) -> None:
        for w in (colour_weight, node_colour_weight):  # the checks of fuse_colour, before anything loads
            fuse_colour(np.zeros((0, 1), np.float32), np.zeros((0, SIGNATURE_DIM), np.float32), w)
        self.colour_weight = float(colour_weight)
        self.node_colour_weight = float(node_colour_weight)
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
        self.device = torch.device(device)
        self.batch_size = batch_size
        self.bf16 = resolve_bf16(bf16, self.device)
        self.channels_last = self.bf16 if channels_last is None else bool(channels_last)
        self.scene_model, self.scene_config = _resolve(scene, self.device, "scene encoder")
        self.object_model, self.object_config = _resolve(objects, self.device, "object encoder")
        fmt = torch.channels_last if self.channels_last else torch.contiguous_format
        for m in (self.scene_model, self.object_model):
            m.to(self.device, memory_format=fmt).eval()

    @property
    def feature_dim(self) -> int:
        return self.scene_config.embedding_dim + (SIGNATURE_DIM if self.node_colour_weight > 0 else 0)

    @property
    def object_feature_dim(self) -> int:
        return self.object_config.embedding_dim + (SIGNATURE_DIM if self.colour_weight > 0 else 0)

    def _autocast(self) -> contextlib.AbstractContextManager:
        if not self.bf16:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)

    def _run(
        self,
        model: CSREncoder,
        inputs: Callable[[np.ndarray, np.ndarray], torch.Tensor],
        ii: np.ndarray,
        jj: np.ndarray,
    ) -> np.ndarray:
        """Embeddings of pairs (ii[k], jj[k]), batch by batch; float32 (len(ii), D). `inputs` builds the
        encoder input of a batch of box index pairs."""
        out = np.empty((len(ii), model.embedding_dim), np.float32)
        fmt = torch.channels_last if self.channels_last else torch.contiguous_format
        for start in range(0, len(ii), self.batch_size):
            bi, bj = ii[start : start + self.batch_size], jj[start : start + self.batch_size]
            x = inputs(bi, bj).to(self.device, memory_format=fmt)
            with self._autocast():
                z = model(x)
            out[start : start + len(bi)] = z.float().cpu().numpy()
        return out

    def encode_frame(self, image: np.ndarray, boxes: np.ndarray | list) -> FrameFeatures:
        """Features of one (H, W, 3) uint8 frame and its (n, 4) boxes (pixels, exclusive max edges)."""
        image = _check_image(image)
        hw = (int(image.shape[0]), int(image.shape[1]))
        clipped = clip_boxes(boxes, hw)
        n = clipped.shape[0]
        d, do = self.feature_dim, self.object_feature_dim
        if n == 0:
            empty = np.zeros((0, d), np.float32)
            return FrameFeatures(empty, empty.copy(), np.zeros((0, do), np.float32), clipped)

        prepared: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        shared: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

        def run_shared(model: SharedTrunkEncoder, ii: np.ndarray, jj: np.ndarray) -> np.ndarray:
            """One trunk pass over the frame, then all pairs (ii[k], jj[k]) from its pooled map."""
            s = model.config.image_size
            if s not in shared:
                shared[s] = frame_inputs(image, clipped, s)
            rgb, unit_boxes = shared[s]
            fmt = torch.channels_last if self.channels_last else torch.contiguous_format
            with self._autocast():
                z = model.encode_pairs(
                    rgb.to(self.device, memory_format=fmt),
                    unit_boxes.to(self.device),
                    torch.from_numpy(ii).to(self.device),
                    torch.from_numpy(jj).to(self.device),
                )
            return z.float().cpu().numpy()

        def run(model: torch.nn.Module, config: EncoderConfig, ii: np.ndarray, jj: np.ndarray) -> np.ndarray:
            if isinstance(model, SharedTrunkEncoder):
                return run_shared(model, ii, jj)
            return self._run(model, builder(config), ii, jj)

        def builder(config: EncoderConfig) -> Callable[[np.ndarray, np.ndarray], torch.Tensor]:
            s = config.image_size
            if config.pair_window < 1:
                # Each pair sees its own window of the frame.
                return lambda bi, bj: make_input(image, clipped[bi], clipped[bj], s, config.pair_window)
            # The whole frame: the scene and object encoders may use different input sizes; each size is
            # resized and its masks rasterised once, and pairs are assembled from them.
            if s not in prepared:
                prepared[s] = (normalize_rgb(resize_rgb(image, s))[0], box_masks(clipped, hw, s))
            rgb, masks = prepared[s]

            def whole_frame(bi: np.ndarray, bj: np.ndarray) -> torch.Tensor:
                x = torch.empty((len(bi), 5, s, s), dtype=torch.float32)
                x[:, :3] = rgb
                x[:, 3] = masks[torch.from_numpy(bi)]
                x[:, 4] = masks[torch.from_numpy(bj)]
                return x

            return whole_frame

        with torch.inference_mode():
            k = np.arange(n * n, dtype=np.int64)
            scene = run(self.scene_model, self.scene_config, k // n, k % n)
            diag = np.arange(n, dtype=np.int64)
            objects = run(self.object_model, self.object_config, diag, diag)
        pairs = edge_pairs(n)
        nodes = scene[diag * n + diag]
        edges = scene[pairs[:, 0] * n + pairs[:, 1]]
        if self.colour_weight > 0 or self.node_colour_weight > 0:
            colour = colour_signatures(image, clipped)
            if self.colour_weight > 0:
                objects = fuse_colour(objects, colour, self.colour_weight)
            if self.node_colour_weight > 0:
                nodes, edges = fuse_node_colour(nodes, edges, colour, self.node_colour_weight)
        return FrameFeatures(nodes, edges, objects, clipped)


def fuse_node_colour(
    nodes: np.ndarray, edges: np.ndarray, colour: np.ndarray, weight: float
) -> tuple[np.ndarray, np.ndarray]:
    """(nodes fused with the boxes' colour signatures at `weight` (`fuse_colour`), edges with as many zero
    columns: their cosines unchanged, the width of the nodes)."""
    fused = fuse_colour(nodes, colour, weight)
    pad = np.zeros((len(edges), fused.shape[1] - edges.shape[1]), np.float32)
    return fused, np.concatenate([edges, pad], axis=1).astype(np.float32, copy=False)


def to_local_graph(
    features: FrameFeatures,
    step: int,
    instance_ids: np.ndarray | list[int] | None = None,
    lifted: Lifted | None = None,
    view: CameraView | None = None,
) -> LocalGraph:
    """The `LocalGraph` of one encoded frame (boxes are the clipped ones), with its 3D grounding if any."""
    return LocalGraph(
        features.boxes,
        features.node_features,
        features.edge_features,
        features.object_features,
        step,
        instance_ids=instance_ids,
        positions=None if lifted is None else lifted.positions,
        extents=None if lifted is None else lifted.extents,
        position_valid=None if lifted is None else lifted.valid,
        view=view,
    )
