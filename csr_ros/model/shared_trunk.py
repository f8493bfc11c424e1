"""A shared-trunk CSR encoder: one backbone pass per frame, then every box pair from pooled features.

The per-pair encoder (`csr_ros.model.encoder.CSREncoder`) runs a whole CNN on each ordered pair (i, j), so a
frame with n boxes costs n^2 backbone passes. This architecture (issue 22) computes the frame's feature map
once and gives each pair its features from it:

- trunk: a ResNet-18-style stack of BasicBlocks of base width `config.width` on the RGB image only
  (ImageNet-normalised, `image_size` square); layer3 (stride 16) plus layer4 (stride 32, upsampled x2), each
  projected 1x1 to `4 * width` channels and summed: one stride-16 map of C = 4 * width channels.
- pooling: exact averages of the map over POOL_BINS x POOL_BINS bins of a box, read from its summed-area
  table (the integral of a piecewise-constant map is bilinear inside each cell, so bilinear lookups of the
  table at the bin corners give exact bin sums, for boxes of any size, fractional edges included), the 16
  weighted table rows of each bin summed by one `embedding_bag`.
- per box: its pooled bins, a MASK_GRID x MASK_GRID occupancy map of the box (the share of each cell the box
  covers: a small, exact stand-in for the per-pair encoder's mask channels) and its geometry.
- per pair: the pooled bins of the union of the two boxes and their relative geometry.
- head: the first layer is linear in [box i terms, box j terms, pair terms], so it is split into a per-box
  "subject" term (n rows), a per-box "object" term (n rows) and a per-pair term (n^2 rows), summed per pair;
  then BatchNorm-ReLU gives the `feature_dim` features (read by linear probes) and the usual
  Linear-BN-ReLU-Linear head and L2 normalisation the embedding.

(i, i) is a node feature and (i, j) an edge feature, exactly as for the per-pair encoder, so the same messages
and graph code apply. Boxes are quantised to the `image_size` pixel grid the same way the per-pair encoder's
masks are (`box_masks`), so both entry points below agree:

- `encode_pairs(image_rgb, boxes, ii, jj)`: one trunk pass, all pairs (what `FrameEncoder` calls);
- `forward(x)` / `features(x)` on the per-pair encoder's (B, 5, S, S) inputs (RGB + the two box masks,
  `make_input`), one trunk pass per row: slow, but drop-in for code written for `CSREncoder`.

Random init (kaiming), from scratch; `random_checkpoint` writes one for tests.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812 (the usual torch alias)
from torch import nn

from csr_ros.model.colour_signature import COLOUR_BINS, SIGNATURE_DIM
from csr_ros.model.encoder import (
    ENCODER_MODELS,
    IMAGENET_MEAN,
    IMAGENET_STD,
    BasicBlock,
    ConfigDims,
    EncoderConfig,
    _boxes_tensor,
    init_weights,
    normalize_rgb,
    projection_head,
    register_config,
    resize_rgb,
)

__all__ = [
    "ARCHITECTURE",
    "COLOUR_ARCHITECTURE",
    "SharedTrunkColourEncoder",
    "central_boxes",
    "colour_bin_map",
    "MASK_GRID",
    "POOL_BINS",
    "SharedTrunkEncoder",
    "box_geometry",
    "mask_boxes",
    "occupancy",
    "frame_inputs",
    "pair_geometry",
    "quantised_boxes",
    "random_checkpoint",
    "sat_pool",
]

ARCHITECTURE = "shared_resnet18"
# The same with layer2's map and a colour signature per box (SharedTrunkColourEncoder).
COLOUR_ARCHITECTURE = "shared_resnet18_colour"
# Input pixels per cell of the colour variant's map (56 x 56 at 224 px), and the share of each side of a box
# its colour signature leaves out (as `colour_signatures`).
COLOUR_STRIDE = 4
COLOUR_SHRINK = 0.2
# Bins per side of a box's pooled features (2: the box's quadrants, C * 4 values per box).
POOL_BINS = 2
# Side of a box's occupancy map.
MASK_GRID = 8
BOX_GEOMETRY_DIM = 10
PAIR_GEOMETRY_DIM = 11
_EPS = 1e-6


# ---------------------------------------------------------------------------------------------------------
# Boxes


def mask_boxes(masks: torch.Tensor) -> torch.Tensor:
    """(B, S, S) binary masks of boxes (as `box_masks` draws them) -> (B, 4) float32 [x0, y0, x1, y1) in
    units of the mask side (0..1): the extent of the mask's nonzero pixels. ValueError for an empty mask."""
    if masks.ndim != 3:
        raise ValueError(f"masks must be (B, S, S), got {tuple(masks.shape)}")
    s_y, s_x = int(masks.shape[1]), int(masks.shape[2])
    cols = masks.detach().float().amax(dim=1) > 0.5  # (B, S_x)
    rows = masks.detach().float().amax(dim=2) > 0.5  # (B, S_y)
    if not bool(cols.any(dim=1).all()) or not bool(rows.any(dim=1).all()):
        raise ValueError("every box mask must have at least one pixel set")

    def extent(inside: torch.Tensor, side: int) -> tuple[torch.Tensor, torch.Tensor]:
        idx = torch.arange(side, device=inside.device)
        lo = torch.where(inside, idx, side).amin(dim=1)
        hi = torch.where(inside, idx, -1).amax(dim=1) + 1
        return lo.float() / side, hi.float() / side

    x0, x1 = extent(cols, s_x)
    y0, y1 = extent(rows, s_y)
    return torch.stack([x0, y0, x1, y1], dim=1)


def box_geometry(boxes: torch.Tensor) -> torch.Tensor:
    """(n, 4) unit-square boxes -> (n, BOX_GEOMETRY_DIM): corners, centre, size, log size."""
    wh = (boxes[:, 2:] - boxes[:, :2]).clamp_min(_EPS)
    centre = (boxes[:, :2] + boxes[:, 2:]) * 0.5
    return torch.cat([boxes, centre, wh, torch.log(wh)], dim=1)


def pair_geometry(boxes: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor) -> torch.Tensor:
    """(P, PAIR_GEOMETRY_DIM) relative geometry of pairs (ii[k], jj[k]) of unit-square `boxes`: centre
    offset, log size ratios, IoU, intersection over each area and the union box (last). (i, i) gives zeros,
    ones and box i."""
    bi, bj = boxes[ii], boxes[jj]
    wh_i = (bi[:, 2:] - bi[:, :2]).clamp_min(_EPS)
    wh_j = (bj[:, 2:] - bj[:, :2]).clamp_min(_EPS)
    offset = (bj[:, :2] + bj[:, 2:]) * 0.5 - (bi[:, :2] + bi[:, 2:]) * 0.5
    inter_wh = (torch.minimum(bi[:, 2:], bj[:, 2:]) - torch.maximum(bi[:, :2], bj[:, :2])).clamp_min(0)
    inter = inter_wh.prod(dim=1, keepdim=True)
    area_i, area_j = wh_i.prod(dim=1, keepdim=True), wh_j.prod(dim=1, keepdim=True)
    iou = inter / (area_i + area_j - inter).clamp_min(_EPS)
    union = torch.cat([torch.minimum(bi[:, :2], bj[:, :2]), torch.maximum(bi[:, 2:], bj[:, 2:])], dim=1)
    ratios = torch.log(wh_j / wh_i)
    return torch.cat([offset, ratios, iou, inter / area_i, inter / area_j, union], dim=1)


def occupancy(boxes: torch.Tensor, grid: int = MASK_GRID) -> torch.Tensor:
    """(n, grid * grid) share of each cell of a grid x grid partition of the unit square that each box covers
    (exact: the product of the two axes' overlaps)."""
    edges = torch.arange(grid + 1, dtype=boxes.dtype, device=boxes.device) / grid

    def axis(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        a = torch.maximum(lo[:, None], edges[None, :-1])
        b = torch.minimum(hi[:, None], edges[None, 1:])
        return (b - a).clamp_min(0) * grid

    ox, oy = axis(boxes[:, 0], boxes[:, 2]), axis(boxes[:, 1], boxes[:, 3])
    return (oy[:, :, None] * ox[:, None, :]).flatten(1)


# ---------------------------------------------------------------------------------------------------------
# Pooling


def _integral(fmap: torch.Tensor) -> torch.Tensor:
    """(C, h, w) -> ((h + 1) * (w + 1), C) summed-area table, zero first row and column, rows flattened."""
    c, h, w = fmap.shape
    table = fmap.new_zeros((c, h + 1, w + 1))
    table[:, 1:, 1:] = fmap.cumsum(dim=1).cumsum(dim=2)
    return table.reshape(c, -1).t().contiguous()


def _taps(h: int, w: int, y: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows of the flattened table and bilinear weights (both (..., 4)) of points (y, x) in cell units."""
    y = y.clamp(0, h)
    x = x.clamp(0, w)
    y0 = y.floor().clamp(max=h - 1)
    x0 = x.floor().clamp(max=w - 1)
    ty, tx = y - y0, x - x0
    base = y0.long() * (w + 1) + x0.long()
    rows = torch.stack([base, base + 1, base + w + 1, base + w + 2], dim=-1)
    weights = torch.stack([(1 - ty) * (1 - tx), (1 - ty) * tx, ty * (1 - tx), ty * tx], dim=-1)
    return rows, weights


def sat_pool(fmap: torch.Tensor, boxes: torch.Tensor, bins: int = POOL_BINS) -> torch.Tensor:
    """Exact averages of the (C, h, w) map over bins x bins bins of each (n, 4) unit-square box:
    (n, C * bins^2), channel-major, then bin rows, then bin columns.

    A bin's sum is table(y1, x1) - table(y0, x1) - table(y1, x0) + table(y0, x0), each a bilinear lookup of
    4 table rows: 16 weighted rows per bin, the bin's area folded into the weights, summed in one
    `embedding_bag` (much faster on a CPU than gathering the corners or grid_sample)."""
    c, h, w = fmap.shape
    n = boxes.shape[0]
    if n == 0:
        return fmap.new_zeros((0, c * bins * bins))
    table = _integral(fmap)
    steps = torch.arange(bins + 1, dtype=fmap.dtype, device=fmap.device) / bins
    xs = (boxes[:, 0:1] + (boxes[:, 2:3] - boxes[:, 0:1]) * steps) * w  # (n, bins + 1)
    ys = (boxes[:, 1:2] + (boxes[:, 3:4] - boxes[:, 1:2]) * steps) * h
    rows, weights = _taps(
        h, w, ys[:, :, None].expand(-1, bins + 1, bins + 1), xs[:, None, :].expand(-1, bins + 1, bins + 1)
    )  # (n, bins + 1, bins + 1, 4): the corners of all bins
    area = (ys[:, 1:] - ys[:, :-1])[:, :, None] * (xs[:, 1:] - xs[:, :-1])[:, None, :]
    bag_rows = torch.cat([rows[:, 1:, 1:], rows[:, :-1, 1:], rows[:, 1:, :-1], rows[:, :-1, :-1]], dim=-1)
    bag_weights = torch.cat(
        [weights[:, 1:, 1:], -weights[:, :-1, 1:], -weights[:, 1:, :-1], weights[:, :-1, :-1]], dim=-1
    ) / area.clamp_min(_EPS).unsqueeze(-1)
    means = F.embedding_bag(
        bag_rows.reshape(-1, 16), table, per_sample_weights=bag_weights.reshape(-1, 16), mode="sum"
    )
    return means.reshape(n, bins, bins, c).permute(0, 3, 1, 2).reshape(n, -1)


# ---------------------------------------------------------------------------------------------------------
# The model


class Trunk(nn.Module):
    """ResNet-18-style trunk on RGB: layer3 and layer4 (upsampled) fused into one stride-16 map."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        stages = []
        in_ch = width
        for k in range(4):
            out_ch = width * 2**k
            stages.append(
                nn.Sequential(BasicBlock(in_ch, out_ch, 1 if k == 0 else 2), BasicBlock(out_ch, out_ch, 1))
            )
            in_ch = out_ch
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        self.out_channels = 4 * width
        self.lateral3 = nn.Conv2d(4 * width, self.out_channels, 1)
        self.lateral4 = nn.Conv2d(8 * width, self.out_channels, 1)

    def levels(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(layer2 output, stride 8, 2 * width channels; the fused stride-16 map, out_channels)."""
        x = F.relu(self.bn1(self.conv1(x)), inplace=True)
        x = F.max_pool2d(x, 3, stride=2, padding=1)
        c2 = self.layer2(self.layer1(x))
        c3 = self.layer3(c2)
        c4 = self.layer4(c3)
        up = F.interpolate(self.lateral4(c4), size=c3.shape[-2:], mode="nearest")
        return c2, F.relu(self.lateral3(c3) + up)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.levels(x)[1]


class SharedTrunkEncoder(ConfigDims, nn.Module):
    """One trunk pass per frame; node/edge/object features of box pairs from the pooled map (module doc)."""

    shared_trunk = True

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        if not isinstance(config, EncoderConfig):
            raise TypeError(f"expected an EncoderConfig, got {type(config).__name__}")
        if config.architecture != ARCHITECTURE:
            raise ValueError(
                f"config {config.name!r}: architecture {config.architecture!r}, need {ARCHITECTURE}"
            )
        if config.pair_window != 1.0:
            raise ValueError(f"config {config.name!r}: the shared trunk sees the whole frame (pair_window 1)")
        self._build(config)

    def _build(self, config: EncoderConfig, fine_channels: int = 0, colour_dim: int = 0) -> None:
        """The layers; a subclass's boxes have `fine_channels` more pooled channels and `colour_dim` more
        values."""
        self.config = config
        self.trunk = Trunk(config.width)
        self.fine_channels = fine_channels
        c = self.trunk.out_channels
        pooled = c * POOL_BINS * POOL_BINS
        box_in = (c + fine_channels) * POOL_BINS * POOL_BINS + colour_dim + MASK_GRID * MASK_GRID
        box_in += BOX_GEOMETRY_DIM
        f = config.feature_dim
        # The split first layer: f(box i) + g(box j) + h(pair), one bias.
        self.subject = nn.Linear(box_in, f, bias=False)
        self.object = nn.Linear(box_in, f, bias=False)
        self.pair = nn.Linear(pooled + PAIR_GEOMETRY_DIM, f)
        self.feature_bn = nn.BatchNorm1d(f)
        self.head = projection_head(config, f)
        init_weights(self)

    def feature_map(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) ImageNet-normalised RGB -> (B, C, S / 16, S / 16) trunk map."""
        self._check_rgb(rgb)
        return self.trunk(rgb)

    def _check_rgb(self, rgb: torch.Tensor) -> None:
        s = self.config.image_size
        if rgb.ndim != 4 or rgb.shape[1] != 3 or rgb.shape[2] != s or rgb.shape[3] != s:
            raise ValueError(
                f"encoder config {self.config.name!r} expects (B, 3, {s}, {s}) RGB, got {tuple(rgb.shape)}"
            )

    def _box_terms(self, fmap: torch.Tensor, boxes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        terms = torch.cat([sat_pool(fmap, boxes), occupancy(boxes), box_geometry(boxes)], dim=1)
        return self.subject(terms), self.object(terms)

    def _pair_terms(
        self, fmap: torch.Tensor, boxes: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor
    ) -> torch.Tensor:
        geometry = pair_geometry(boxes, ii, jj)
        deep = fmap[: self.trunk.out_channels]  # the union box's context: the stride-16 map's channels
        return self.pair(torch.cat([sat_pool(deep, geometry[:, -4:]), geometry], dim=1))

    def embed(self, pre: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(features, L2-normalised embeddings), float32, of first-layer pre-activations (`pair_terms`). In
        training mode its BatchNorms see the whole batch, so a trainer concatenates the pairs of all its
        frames' `pair_terms` first."""
        feats = F.relu(self.feature_bn(pre))
        z = self.head(feats)
        return feats.float(), F.normalize(z.float(), dim=1)

    def pair_terms(
        self, fmap: torch.Tensor, boxes: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor
    ) -> torch.Tensor:
        """(P, feature_dim) first-layer pre-activations of pairs (ii[k], jj[k]) of the (n, 4) unit-square
        `boxes` of one frame whose trunk map is `fmap` (C, h, w): subject term of i + object term of j + pair
        term."""
        fmap = fmap.float()  # the summed-area table in float32 even under bf16 autocast
        boxes = boxes.to(fmap.device, torch.float32)
        ii, jj = ii.to(fmap.device), jj.to(fmap.device)
        subject, obj = self._box_terms(fmap, boxes)
        return subject[ii] + obj[jj] + self._pair_terms(fmap, boxes, ii, jj)

    def pairs_from_map(
        self, fmap: torch.Tensor, boxes: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(features (P, feature_dim), embeddings (P, embedding_dim)) of pairs (ii[k], jj[k]) of one frame."""
        return self.embed(self.pair_terms(fmap, boxes, ii, jj))

    def encode_pairs(
        self, rgb: torch.Tensor, boxes: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor
    ) -> torch.Tensor:
        """L2-normalised embeddings (P, embedding_dim) of pairs (ii[k], jj[k]) of one frame: `rgb`
        (1, 3, S, S) normalised, `boxes` (n, 4) in the unit square (`mask_boxes` of the frame's masks)."""
        if rgb.ndim != 4 or rgb.shape[0] != 1:
            raise ValueError(f"encode_pairs takes one frame (1, 3, S, S), got {tuple(rgb.shape)}")
        return self.pairs_from_map(self.feature_map(rgb)[0], boxes, ii, jj)[1]

    def _check(self, x: torch.Tensor) -> None:
        s = self.config.image_size
        if x.ndim != 4 or x.shape[1] != 5 or x.shape[2] != s or x.shape[3] != s:
            raise ValueError(
                f"encoder config {self.config.name!r} expects (B, 5, {s}, {s}) input, got {tuple(x.shape)}"
            )

    def forward_both(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(features, embeddings) of per-pair inputs (B, 5, S, S) (`make_input`): one trunk pass per row."""
        self._check(x)
        fmaps = self.feature_map(x[:, :3])
        boxes_i, boxes_j = mask_boxes(x[:, 3]).to(x.device), mask_boxes(x[:, 4]).to(x.device)
        pre = []
        zero, one = (
            torch.zeros(1, dtype=torch.long, device=x.device),
            torch.ones(1, dtype=torch.long, device=x.device),
        )
        for k in range(x.shape[0]):
            boxes = torch.stack([boxes_i[k], boxes_j[k]])
            pre.append(self.pair_terms(fmaps[k], boxes, zero, one))
        return self.embed(torch.cat(pre) if pre else fmaps.new_zeros((0, self.config.feature_dim)))

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(B, feature_dim) float32 features before the head (for linear probes)."""
        return self.forward_both(x)[0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, embedding_dim) float32 L2-normalised embedding."""
        return self.forward_both(x)[1]


def quantised_boxes(boxes: Any, source_hw: tuple[int, int], image_size: int) -> torch.Tensor:
    """(n, 4) float32 unit-square boxes: `mask_boxes(box_masks(boxes, source_hw, image_size))`, the extent of
    the pixels the per-pair encoder's masks would set, computed per axis (no (n, S, S) masks)."""
    b = _boxes_tensor(boxes, "boxes")
    h, w = int(source_hw[0]), int(source_hw[1])
    s = int(image_size)
    grid = torch.arange(s, dtype=torch.float64) + 0.5
    idx = torch.arange(s)

    def axis(lo: torch.Tensor, hi: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
        # The same pixel-centre rule as `box_masks`, one axis at a time.
        centres = grid * scale
        inside = (centres[None, :] >= lo[:, None]) & (centres[None, :] < hi[:, None])
        first = torch.where(inside, idx, s).amin(dim=1)
        last = torch.where(inside, idx, -1).amax(dim=1) + 1
        mid = ((lo + hi) * 0.5 / scale).floor().clamp(0, s - 1).long()
        empty = ~inside.any(dim=1)
        first, last = torch.where(empty, mid, first), torch.where(empty, mid + 1, last)
        return first.float() / s, last.float() / s

    x0, x1 = axis(b[:, 0], b[:, 2], w / s)
    y0, y1 = axis(b[:, 1], b[:, 3], h / s)
    return torch.stack([x0, y0, x1, y1], dim=1)


def frame_inputs(image: Any, boxes: Any, image_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(normalised RGB (1, 3, S, S), unit-square boxes (n, 4)) of one uint8 frame and its (n, 4) source-pixel
    boxes, quantised as the per-pair encoder's masks are (`quantised_boxes`)."""
    hw = (int(image.shape[0]), int(image.shape[1]))
    return normalize_rgb(resize_rgb(image, image_size)), quantised_boxes(boxes, hw, image_size)


def random_checkpoint(
    path: str | os.PathLike[str], config: EncoderConfig | str = "shared_tiny", seed: int = 0
) -> Path:
    """Write a random-init shared-trunk checkpoint (an ordinary `save_checkpoint` file) to `path`. The BN
    running statistics are set to non-trivial values so eval mode is exercised."""
    from csr_ros.model.checkpoint import save_checkpoint
    from csr_ros.model.encoder import build_encoder, get_config

    cfg = get_config(config) if isinstance(config, str) else config
    torch.manual_seed(seed)
    model = build_encoder(cfg)
    if not isinstance(model, SharedTrunkEncoder):
        raise ValueError(f"config {cfg.name!r} is not a shared-trunk config")
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d | nn.BatchNorm1d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    return save_checkpoint(
        path, model.eval(), cfg, extra={"note": "random init (shared_trunk.random_checkpoint)"}
    )


# ---------------------------------------------------------------------------------------------------------
# The shared trunk with fine and colour terms per box


def colour_bin_map(rgb: torch.Tensor, stride: int = COLOUR_STRIDE) -> torch.Tensor:
    """(B, 3, S, S) ImageNet-normalised RGB -> (B, SIGNATURE_DIM, S / stride, S / stride): the share of each
    stride x stride cell's pixels in each bin of the joint hue x saturation x value histogram of
    `colour_signature.COLOUR_BINS` (hue-major, as `colour_signatures` orders its bins). Not differentiable
    (a fixed input of the head)."""
    b, _, h, w = rgb.shape
    if h % stride or w % stride:
        raise ValueError(f"colour_bin_map: a {h} x {w} image is not a whole number of {stride}-pixel cells")
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32, device=rgb.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32, device=rgb.device).view(1, 3, 1, 1)
    x = (rgb.detach().float() * std + mean).clamp(0, 1)
    r, g, bl = x[:, 0], x[:, 1], x[:, 2]
    v, _ = x.max(dim=1)
    c = v - x.min(dim=1).values
    sat = torch.where(v > 0, c / v.clamp_min(_EPS), torch.zeros_like(v))
    safe = c.clamp_min(_EPS)
    hue = torch.where(
        v == r, ((g - bl) / safe) % 6, torch.where(v == g, (bl - r) / safe + 2, (r - g) / safe + 4)
    )
    hue = torch.where(c > 0, hue / 6, torch.zeros_like(hue))  # [0, 1)
    hb, sb, vb = COLOUR_BINS
    code = ((hue * hb).long().clamp(0, hb - 1) * sb + (sat * sb).long().clamp(0, sb - 1)) * vb + (
        (v * vb).long().clamp(0, vb - 1)
    )
    hc, wc = h // stride, w // stride
    cell = (torch.arange(h, device=rgb.device) // stride)[:, None] * wc + (
        torch.arange(w, device=rgb.device) // stride
    )[None, :]
    frame = torch.arange(b, device=rgb.device)[:, None, None]
    index = (frame * SIGNATURE_DIM + code) * (hc * wc) + cell[None]
    counts = torch.bincount(index.reshape(-1), minlength=b * SIGNATURE_DIM * hc * wc)
    return counts.reshape(b, SIGNATURE_DIM, hc, wc).float() / float(stride * stride)


def central_boxes(boxes: torch.Tensor, shrink: float = COLOUR_SHRINK) -> torch.Tensor:
    """(n, 4) unit-square boxes with `shrink` of each side left out (less of the surface behind)."""
    wh = boxes[:, 2:] - boxes[:, :2]
    return torch.cat([boxes[:, :2] + shrink * wh, boxes[:, 2:] - shrink * wh], dim=1)


class SharedTrunkColourEncoder(SharedTrunkEncoder):
    """The shared trunk with two more per-box terms (issue 22): layer2's finer map (stride 8) pooled beside
    the fused stride-16 map, and the colour signature of the box's centre from a stride-4 colour-bin map.

    The stride-16 map sees far around a box (its context dominated the first trained encoders' node
    features, docs/encoders.md); layer2 sees less of it, and the colour signature nothing but the box. The
    colour signature (a fixed input, as `colour_signatures` but from the 224-px image the trunk sees) is the
    cue a plain histogram tracks with; the learned head weighs it against the rest. A frame's "map" is the
    three maps (stride 16, 8 and 4), each at its own resolution, flattened into one row (B, L), so trainers
    and `pair_terms` take it as they take the plain trunk's map."""

    def __init__(self, config: EncoderConfig) -> None:
        if config.architecture != COLOUR_ARCHITECTURE:
            raise ValueError(
                f"config {config.name!r}: architecture {config.architecture!r}, need {COLOUR_ARCHITECTURE}"
            )
        if config.image_size % 16:
            raise ValueError(f"config {config.name!r}: image_size must be a multiple of 16 (the colour map)")
        nn.Module.__init__(self)
        self._build(config, fine_channels=2 * config.width, colour_dim=SIGNATURE_DIM)
        s = config.image_size
        self._shapes = (
            (self.trunk.out_channels, s // 16, s // 16),
            (self.fine_channels, s // 8, s // 8),
            (SIGNATURE_DIM, s // COLOUR_STRIDE, s // COLOUR_STRIDE),
        )

    def feature_map(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) ImageNet-normalised RGB -> (B, L): the stride-16, layer2 (stride 8) and colour-bin
        (stride 4) maps of each frame, flattened and concatenated (`_unpack`)."""
        self._check_rgb(rgb)
        c2, deep = self.trunk.levels(rgb)
        colour = colour_bin_map(rgb).to(deep.dtype)
        for m, shape in zip((deep, c2, colour), self._shapes, strict=True):
            if tuple(m.shape[1:]) != shape:  # a trunk whose strides are not the assumed ones
                raise ValueError(f"map of shape {tuple(m.shape[1:])}, expected {shape}")
        return torch.cat([m.flatten(1) for m in (deep, c2, colour)], dim=1)

    def _unpack(self, fmap: torch.Tensor) -> list[torch.Tensor]:
        """One frame's (L,) row of `feature_map` -> [stride-16 map, layer2 map, colour-bin map]."""
        sizes = [c * h * w for c, h, w in self._shapes]
        return [part.reshape(shape) for part, shape in zip(fmap.split(sizes), self._shapes, strict=True)]

    def _box_terms(self, fmap: torch.Tensor, boxes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        deep, fine, bins = self._unpack(fmap)
        colour = sat_pool(bins, central_boxes(boxes), bins=1).clamp_min(0).sqrt()
        colour = F.normalize(colour, dim=1)
        # Per channel and bin, as the plain trunk's layout: the stride-16 channels, then layer2's.
        pooled = torch.cat(
            [sat_pool(deep, boxes).reshape(len(boxes), -1), sat_pool(fine, boxes).reshape(len(boxes), -1)],
            dim=1,
        )
        terms = torch.cat([pooled, colour, occupancy(boxes), box_geometry(boxes)], dim=1)
        return self.subject(terms), self.object(terms)

    def _pair_terms(
        self, fmap: torch.Tensor, boxes: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor
    ) -> torch.Tensor:
        return super()._pair_terms(self._unpack(fmap)[0], boxes, ii, jj)


ENCODER_MODELS[ARCHITECTURE] = SharedTrunkEncoder
ENCODER_MODELS[COLOUR_ARCHITECTURE] = SharedTrunkColourEncoder

# The shared-trunk encoder at 224 px with a width-32 trunk (issue 22; docs/encoders.md); "shared_tiny" is for
# tests.
register_config(EncoderConfig("shared32", image_size=224, width=32, architecture=ARCHITECTURE))
# The same with layer2's map and a colour signature per box; "shared_tiny_colour" for tests.
register_config(EncoderConfig("shared32c", image_size=224, width=32, architecture=COLOUR_ARCHITECTURE))
# Tiny test configs of both architectures, at the same sizes.
for _name, _architecture in (("shared_tiny", ARCHITECTURE), ("shared_tiny_colour", COLOUR_ARCHITECTURE)):
    register_config(
        EncoderConfig(
            _name,
            image_size=32,
            width=8,
            feature_dim=32,
            head_hidden=16,
            embedding_dim=24,
            architecture=_architecture,
        )
    )
