"""The CSR pair encoder f_CSR(I, r_i, r_j): a 5-channel ResNet-18 with a 512-256-512 MLP head, in plain torch.

Input: RGB normalised with the ImageNet mean/std, then two full-frame binary masks (1 inside box i, 1 inside
box j), all at `image_size` x `image_size`. A config with `pair_window` < 1 sees, instead of the whole frame,
a window centred on the pair (`pair_windows`), zoomed to `image_size`: a small move then spans more pixels.
The backbone (global-average-pooled) feeds a linear layer to `feature_dim` ("features before the head", read
by linear probes); the head Linear-BN-ReLU-Linear maps them to the embedding, which is L2-normalised. i == j
gives a node feature, i != j an edge feature.

Configs and backbone architectures live in small registries (`CONFIGS`, `ARCHITECTURES`), so a faster variant
is one `register_config` / `ARCHITECTURES[...] = builder` away and callers only pass an `EncoderConfig`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the usual torch alias)
from torch import nn

__all__ = [
    "ARCHITECTURES",
    "CONFIGS",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "ENCODER_MODELS",
    "CSREncoder",
    "EncoderConfig",
    "box_masks",
    "build_encoder",
    "get_config",
    "make_input",
    "normalize_rgb",
    "pair_crops",
    "pair_windows",
    "register_config",
    "resize_rgb",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# Smallest input the stride-32 ResNet stem handles without degenerate feature maps.
MIN_IMAGE_SIZE = 16
# A pair window is at least this many times the pair's union box on each axis, so both boxes keep context.
PAIR_WINDOW_MARGIN = 1.25


@dataclass(frozen=True)
class EncoderConfig:
    """Shape of one encoder. `width` is the ResNet base width (64 = standard ResNet-18)."""

    name: str
    image_size: int = 224
    width: int = 64
    feature_dim: int = 512
    head_hidden: int = 256
    embedding_dim: int = 512
    in_channels: int = 5
    architecture: str = "resnet18"
    # Side of the window the encoder sees, as a fraction of the frame's (centred on the union of the pair's
    # boxes, never smaller than PAIR_WINDOW_MARGIN times it); 1.0 is the whole frame, the paper's input.
    pair_window: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"config name must be a non-empty string, got {self.name!r}")
        if not isinstance(self.architecture, str) or not self.architecture:
            raise ValueError(f"architecture must be a non-empty string, got {self.architecture!r}")
        for field in ("image_size", "width", "feature_dim", "head_hidden", "embedding_dim", "in_channels"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"config {self.name!r}: {field} must be a positive integer, got {value!r}")
            object.__setattr__(self, field, int(value))
        window = self.pair_window
        if isinstance(window, bool) or not isinstance(window, int | float | np.number) or not 0 < window <= 1:
            raise ValueError(f"config {self.name!r}: pair_window must be in (0, 1], got {window!r}")
        object.__setattr__(self, "pair_window", float(window))
        if self.image_size < MIN_IMAGE_SIZE:
            raise ValueError(
                f"config {self.name!r}: image_size must be >= {MIN_IMAGE_SIZE}, got {self.image_size}"
            )

    def same_weights_as(self, other: EncoderConfig) -> bool:
        """Whether an encoder of `other` has weights of the same shapes: every field but the name and the
        input (size and window: the backbone is global-average-pooled, so its weights do not depend on it)."""
        same_input = dict(name=other.name, image_size=other.image_size, pair_window=other.pair_window)
        return dataclasses.replace(self, **same_input) == other

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-able), the form stored in checkpoints."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EncoderConfig:
        """Inverse of `to_dict`; unknown or missing keys raise ValueError."""
        if not isinstance(data, Mapping):
            raise ValueError(f"encoder config must be a mapping, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"encoder config has unknown keys {unknown}")
        if "name" not in data:
            raise ValueError("encoder config has no 'name'")
        return cls(**dict(data))


CONFIGS: dict[str, EncoderConfig] = {}


def register_config(config: EncoderConfig, overwrite: bool = False) -> EncoderConfig:
    """Add `config` to `CONFIGS` under its name; re-registering a different config needs overwrite=True."""
    if not isinstance(config, EncoderConfig):
        raise TypeError(f"expected an EncoderConfig, got {type(config).__name__}")
    old = CONFIGS.get(config.name)
    if old is not None and old != config and not overwrite:
        raise ValueError(f"encoder config {config.name!r} is already registered as {old}")
    CONFIGS[config.name] = config
    return config


def get_config(name: str) -> EncoderConfig:
    """The registered config `name`; KeyError listing the known names otherwise."""
    try:
        return CONFIGS[name]
    except (KeyError, TypeError):
        raise KeyError(f"unknown encoder config {name!r}; known: {sorted(CONFIGS)}") from None


# The paper's setting; "fast" is the CPU-friendly candidate (~3.5x fewer pixels, 1/4 the channels' FLOPs);
# "tiny" exists for tests only.
register_config(EncoderConfig("paper", image_size=224, width=64))
register_config(EncoderConfig("fast", image_size=128, width=32))
# "fast" at 192 px (2.25x the pixels): the weights are the same shapes, so it can start from a "fast" encoder.
register_config(EncoderConfig("fast192", image_size=192, width=32))
# "fast192" seeing a window of half (a third) of the frame's side around each pair, zoomed 2x (3x): an
# experiment that did not beat the whole frame (config/training/experiments/stage9_window*.yaml;
# docs/encoders.md).
register_config(EncoderConfig("fast192_window50", image_size=192, width=32, pair_window=0.5))
register_config(EncoderConfig("fast192_window33", image_size=192, width=32, pair_window=0.33))
register_config(
    EncoderConfig("tiny", image_size=32, width=8, feature_dim=32, head_hidden=16, embedding_dim=24)
)


# ---------------------------------------------------------------------------------------------------------
# Backbones


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 convs with a (projected when the shape changes) identity shortcut."""

    def __init__(self, in_ch: int, out_ch: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), nn.BatchNorm2d(out_ch)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)), inplace=True)
        out = self.bn2(self.conv2(out))
        return F.relu(out + identity, inplace=True)


class ResNetBackbone(nn.Module):
    """ResNet with BasicBlocks up to the global average pool; output (B, out_channels)."""

    def __init__(self, in_channels: int, width: int, layers: tuple[int, ...] = (2, 2, 2, 2)) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        stages = []
        in_ch = width
        for k, blocks in enumerate(layers):
            out_ch = width * 2**k
            stage = [BasicBlock(in_ch, out_ch, 1 if k == 0 else 2)]
            stage += [BasicBlock(out_ch, out_ch, 1) for _ in range(blocks - 1)]
            stages.append(nn.Sequential(*stage))
            in_ch = out_ch
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        self.out_channels = in_ch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.bn1(self.conv1(x)), inplace=True)
        x = F.max_pool2d(x, 3, stride=2, padding=1)
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return torch.flatten(F.adaptive_avg_pool2d(x, 1), 1)


def _resnet18(config: EncoderConfig) -> nn.Module:
    return ResNetBackbone(config.in_channels, config.width, (2, 2, 2, 2))


# name -> builder of a backbone module mapping (B, in_channels, S, S) to (B, out_channels) pooled features;
# the module must expose `out_channels`.
ARCHITECTURES: dict[str, Callable[[EncoderConfig], nn.Module]] = {"resnet18": _resnet18}


def projection_head(config: EncoderConfig, in_dim: int) -> nn.Sequential:
    """The MoCo projection head on the features: Linear, BatchNorm, ReLU, Linear to the embedding."""
    return nn.Sequential(
        nn.Linear(in_dim, config.head_hidden),
        nn.BatchNorm1d(config.head_hidden),
        nn.ReLU(inplace=True),
        nn.Linear(config.head_hidden, config.embedding_dim),
    )


def init_weights(model: nn.Module) -> None:
    """The encoders' initialisation: Kaiming-normal convolutions, unit BatchNorm; Linear layers keep torch's
    default (kaiming-uniform)."""
    for m in model.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, nn.BatchNorm2d | nn.BatchNorm1d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


class ConfigDims:
    """feature_dim and embedding_dim of an encoder, from its config (both architectures)."""

    config: EncoderConfig

    @property
    def feature_dim(self) -> int:
        return self.config.feature_dim

    @property
    def embedding_dim(self) -> int:
        return self.config.embedding_dim


class CSREncoder(ConfigDims, nn.Module):
    """Backbone -> fc (features) -> MLP head -> L2-normalised embedding; kaiming init, from scratch."""

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        if not isinstance(config, EncoderConfig):
            raise TypeError(f"expected an EncoderConfig, got {type(config).__name__}")
        builder = ARCHITECTURES.get(config.architecture)
        if builder is None:
            raise ValueError(
                f"config {config.name!r}: unknown architecture {config.architecture!r}; "
                f"known: {sorted(ARCHITECTURES)}"
            )
        self.config = config
        self.backbone = builder(config)
        self.fc = nn.Linear(int(self.backbone.out_channels), config.feature_dim)
        self.head = projection_head(config, config.feature_dim)
        init_weights(self)

    def _check(self, x: torch.Tensor) -> None:
        c, s = self.config.in_channels, self.config.image_size
        if x.ndim != 4 or x.shape[1] != c:
            raise ValueError(f"encoder input must be (B, {c}, H, W), got {tuple(x.shape)}")
        if x.shape[2] != s or x.shape[3] != s:
            # Other sizes would run (global pooling) but silently differ from what the model was trained on.
            raise ValueError(
                f"encoder config {self.config.name!r} expects {s}x{s} input, got {tuple(x.shape)}"
            )

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(B, feature_dim) float32 features before the head (for linear probes)."""
        self._check(x)
        return self.fc(self.backbone(x)).float()

    def forward_both(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(features (B, feature_dim), L2-normalised embedding (B, embedding_dim)), both float32."""
        feats = self.features(x)
        z = self.head(feats)
        # Normalise in float32 even under bf16 autocast, so outputs are unit-norm to fp32 precision.
        return feats, F.normalize(z.float(), dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, embedding_dim) float32 L2-normalised embedding."""
        return self.forward_both(x)[1]


# architecture -> whole-model class, for architectures that are not a backbone in front of the CSREncoder head
# (the shared-trunk encoder, `csr_ros.model.shared_trunk`, registers itself here); the others are CSREncoders.
ENCODER_MODELS: dict[str, Callable[[EncoderConfig], nn.Module]] = {}


def build_encoder(config: EncoderConfig) -> nn.Module:
    """A random-init encoder of `config`: its `ENCODER_MODELS` class, else a `CSREncoder`."""
    if not isinstance(config, EncoderConfig):
        raise TypeError(f"expected an EncoderConfig, got {type(config).__name__}")
    model_class = ENCODER_MODELS.get(config.architecture)
    return CSREncoder(config) if model_class is None else model_class(config)


# ---------------------------------------------------------------------------------------------------------
# Inputs


def _as_image_batch(images: np.ndarray | torch.Tensor) -> torch.Tensor:
    t = torch.as_tensor(np.ascontiguousarray(images) if isinstance(images, np.ndarray) else images)
    if t.dtype != torch.uint8:
        raise ValueError(f"images must be uint8, got {t.dtype}")
    if t.ndim == 3:
        t = t.unsqueeze(0)
    if t.ndim != 4 or t.shape[3] != 3 or t.shape[1] < 1 or t.shape[2] < 1:
        raise ValueError(f"images must be (H, W, 3) or (B, H, W, 3) uint8, got shape {tuple(t.shape)}")
    return t


def resize_rgb(images: np.ndarray | torch.Tensor, image_size: int) -> torch.Tensor:
    """uint8 (H, W, 3) or (B, H, W, 3) -> float32 (B, 3, S, S) in [0, 1].

    Resizing (to a square; the aspect is not kept, the masks are scaled per axis alike) is cv2.INTER_AREA on
    the uint8 image, one image at a time: the same resampling the MoCo trainer applies to its training crops,
    so train and inference inputs agree. An image already S x S is not resampled (exact).
    """
    t = _as_image_batch(images)
    if t.shape[1] != image_size or t.shape[2] != image_size:
        arr = t.numpy()
        t = torch.from_numpy(
            np.stack([cv2.resize(im, (image_size, image_size), interpolation=cv2.INTER_AREA) for im in arr])
        )
    return t.permute(0, 3, 1, 2).float().div_(255.0).contiguous()


def normalize_rgb(rgb: torch.Tensor) -> torch.Tensor:
    """(B, 3, S, S) [0, 1] -> ImageNet mean/std normalised (a new tensor)."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=rgb.dtype, device=rgb.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=rgb.dtype, device=rgb.device).view(1, 3, 1, 1)
    return (rgb - mean) / std


def _boxes_tensor(boxes: np.ndarray | torch.Tensor, name: str) -> torch.Tensor:
    b = torch.as_tensor(np.asarray(boxes, dtype=np.float64) if not isinstance(boxes, torch.Tensor) else boxes)
    b = b.to(torch.float64)
    if b.ndim == 1 and b.shape[0] == 4:
        b = b.unsqueeze(0)
    if b.ndim != 2 or b.shape[1] != 4:
        raise ValueError(f"{name} must have shape (B, 4), got {tuple(b.shape)}")
    bad = ~torch.isfinite(b).all(dim=1) | (b[:, 2] <= b[:, 0]) | (b[:, 3] <= b[:, 1])
    if bool(bad.any()):
        k = int(torch.nonzero(bad)[0, 0])
        raise ValueError(
            f"{name}[{k}] = {b[k].tolist()} is not a finite box with x_max > x_min and y_max > y_min"
        )
    return b


def box_masks(boxes: np.ndarray | torch.Tensor, source_hw: tuple[int, int], image_size: int) -> torch.Tensor:
    """Binary masks (B, S, S) float32 of boxes [x_min, y_min, x_max, y_max) given in source-image pixels.

    Pixel-centre convention: output pixel (v, u) covers source x in [u, u + 1) * W / S, and lies inside a box
    when its centre (u + 0.5) * W / S is in [x_min, x_max) (same for y). At S == W this is exactly the pixels
    x_min <= u < x_max of an integer box. A box too thin to contain any pixel centre along an axis still gets
    the one pixel holding its centre on that axis, so no box is ever invisible to the encoder.
    """
    b = _boxes_tensor(boxes, "boxes")
    h, w = int(source_hw[0]), int(source_hw[1])
    s = int(image_size)
    grid = torch.arange(s, dtype=torch.float64) + 0.5

    def axis(lo: torch.Tensor, hi: torch.Tensor, scale: float) -> torch.Tensor:
        centres = grid * scale
        inside = (centres[None, :] >= lo[:, None]) & (centres[None, :] < hi[:, None])
        empty = ~inside.any(dim=1)
        if bool(empty.any()):
            mid = ((lo + hi) * 0.5 / scale).floor().clamp(0, s - 1).long()
            rows = torch.nonzero(empty)[:, 0]
            inside[rows, mid[rows]] = True
        return inside

    mx = axis(b[:, 0], b[:, 2], w / s)
    my = axis(b[:, 1], b[:, 3], h / s)
    return (my[:, :, None] & mx[:, None, :]).float()


def pair_windows(
    boxes_i: np.ndarray | torch.Tensor,
    boxes_j: np.ndarray | torch.Tensor,
    source_hw: tuple[int, int],
    fraction: float,
) -> np.ndarray:
    """Integer windows (B, 4) [x0, y0, x1, y1) of the frame that a `pair_window` encoder sees.

    Each is `fraction` of the frame's side on each axis, widened (keeping the frame's aspect) until it is at
    least PAIR_WINDOW_MARGIN times the union of the two boxes (clipped to the image) on both axes, centred on
    the union and shifted to lie inside the frame. fraction 1 gives the whole frame.
    """
    bi = _boxes_tensor(boxes_i, "boxes_i").numpy()
    bj = _boxes_tensor(boxes_j, "boxes_j").numpy()
    if bi.shape[0] != bj.shape[0]:
        raise ValueError(f"boxes_i has {bi.shape[0]} rows but boxes_j has {bj.shape[0]}")
    return _windows(bi, bj, source_hw, fraction)


def _windows(bi: np.ndarray, bj: np.ndarray, source_hw: tuple[int, int], fraction: float) -> np.ndarray:
    """`pair_windows` of checked float64 (B, 4) box arrays."""
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction!r}")
    size = np.array([source_hw[1], source_hw[0]], np.float64)  # (w, h)
    lo = np.clip(np.minimum(bi[:, :2], bj[:, :2]), 0, size)
    hi = np.clip(np.maximum(bi[:, 2:], bj[:, 2:]), 0, size)
    # One scale for both axes keeps the frame's aspect, so objects are resized as in the whole frame.
    scale = np.maximum(fraction, (PAIR_WINDOW_MARGIN * (hi - lo) / size).max(axis=1, keepdims=True))
    side = np.clip(np.ceil(np.minimum(scale, 1.0) * size), 1, size)
    origin = np.clip(np.round((lo + hi - side) / 2), 0, size - side)
    return np.concatenate([origin, origin + side], axis=1).astype(np.int64)


def pair_crops(
    images: np.ndarray | torch.Tensor,
    boxes_i: np.ndarray | torch.Tensor,
    boxes_j: np.ndarray | torch.Tensor,
    image_size: int,
    fraction: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each pair's window (`pair_windows`) resized to image_size: crops (B, S, S, 3) uint8 and both boxes in
    crop pixels (float64 (B, 4), clipped to the crop, at least one crop pixel wide so no box vanishes).

    `images` is one (H, W, 3) image shared by all pairs or a batch (B, H, W, 3). The resampling is
    cv2.INTER_AREA, as in `resize_rgb`.
    """
    t = _as_image_batch(images).numpy()
    bi = _boxes_tensor(boxes_i, "boxes_i").numpy()
    bj = _boxes_tensor(boxes_j, "boxes_j").numpy()
    n = bi.shape[0]
    if bj.shape[0] != n:
        raise ValueError(f"boxes_i has {n} rows but boxes_j has {bj.shape[0]}")
    if t.shape[0] not in (1, n):
        raise ValueError(f"{t.shape[0]} images for {n} box pairs (need 1 or {n})")
    windows = _windows(bi, bj, (t.shape[1], t.shape[2]), fraction)
    s = int(image_size)
    crops = np.empty((n, s, s, 3), np.uint8)
    for k, (x0, y0, x1, y1) in enumerate(windows):
        crop = t[k if t.shape[0] > 1 else 0, y0:y1, x0:x1]
        same = crop.shape[:2] == (s, s)
        crops[k] = crop if same else cv2.resize(crop, (s, s), interpolation=cv2.INTER_AREA)
    origin = np.tile(windows[:, :2], 2).astype(np.float64)
    scale = s / np.tile(windows[:, 2:] - windows[:, :2], 2).astype(np.float64)

    def to_crop(b: np.ndarray) -> np.ndarray:
        c = np.clip((b - origin) * scale, 0, s)
        # A box clipped to the window's edge keeps one pixel, so the masks always show it.
        c[:, 2:] = np.maximum(c[:, 2:], np.minimum(c[:, :2] + 1, s))
        c[:, :2] = np.minimum(c[:, :2], c[:, 2:] - 1)
        return c

    return crops, to_crop(bi), to_crop(bj)


def make_input(
    images: np.ndarray | torch.Tensor,
    boxes_i: np.ndarray | torch.Tensor,
    boxes_j: np.ndarray | torch.Tensor,
    image_size: int,
    pair_window: float = 1.0,
) -> torch.Tensor:
    """Encoder input (B, 5, S, S) float32: normalised RGB, mask of box i, mask of box j.

    `images` is one uint8 (H, W, 3) image shared by all B pairs (resized once) or a batch (B, H, W, 3).
    Boxes are (B, 4) [x_min, y_min, x_max, y_max) in source pixels (see `box_masks`); they are not clipped
    here (pixels outside the image simply do not exist), but must be finite and non-empty. pair_window < 1
    gives each pair its window of the frame (`pair_crops`), the input of a config with that `pair_window`.
    """
    t = _as_image_batch(images)
    bi = _boxes_tensor(boxes_i, "boxes_i")
    bj = _boxes_tensor(boxes_j, "boxes_j")
    if bi.shape[0] != bj.shape[0]:
        raise ValueError(f"boxes_i has {bi.shape[0]} rows but boxes_j has {bj.shape[0]}")
    n = bi.shape[0]
    if t.shape[0] not in (1, n):
        raise ValueError(f"{t.shape[0]} images for {n} box pairs (need 1 or {n})")
    if pair_window < 1:
        crops, ci, cj = pair_crops(t, bi, bj, image_size, pair_window)
        t, bi, bj = torch.from_numpy(crops), torch.from_numpy(ci), torch.from_numpy(cj)
    rgb = normalize_rgb(resize_rgb(t, image_size))
    hw = (int(t.shape[1]), int(t.shape[2]))
    out = torch.empty((n, 5, image_size, image_size), dtype=torch.float32)
    out[:, :3] = rgb  # broadcasts a single image over all pairs
    out[:, 3] = box_masks(bi, hw, image_size)
    out[:, 4] = box_masks(bj, hw, image_size)
    return out


# Registers the shared-trunk architecture and its configs (it imports this module, hence at the end).
from csr_ros.model import shared_trunk as _shared_trunk  # noqa: E402, F401
from csr_ros.model import shared_trunk_lite as _shared_trunk_lite  # noqa: E402, F401
