"""Encoder checkpoints that load with `torch.load(..., weights_only=True)`: no pickled code, only data.

File content (a torch.save'd dict of tensors and plain containers):

    {"format": "csr_ros.encoder", "version": 1, "config": EncoderConfig.to_dict(),
     "state_dict": {name: tensor}, "extra": JSON-able dict (training info, data seeds, metrics)}

Writes are atomic (temp file in the same directory, fsync, rename), so a crash never leaves a half-written
checkpoint under the final name.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from csr_ros.atomic_file import atomic_write
from csr_ros.model.encoder import CSREncoder, EncoderConfig, build_encoder

__all__ = [
    "FORMAT",
    "SHIPPED_KINDS",
    "VERSION",
    "CheckpointError",
    "load_checkpoint",
    "read_checkpoint",
    "resolve_checkpoint",
    "save_checkpoint",
    "shipped_checkpoint",
]

FORMAT = "csr_ros.encoder"
VERSION = 1
_MAX_LISTED = 5


class CheckpointError(ValueError):
    """A checkpoint file that exists but cannot be used (corrupt, foreign, wrong version, mismatched)."""


def _first_line(text: str) -> str:
    """The informative part of a torch.load error (its weights_only errors start with boilerplate)."""
    marker = "WeightsUnpickler error:"
    if marker in text:
        text = text[text.index(marker) + len(marker) :]
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return (lines[0] if lines else "no message")[:200]


def _json_extra(extra: Mapping[str, Any] | None) -> dict[str, Any]:
    if extra is None:
        return {}
    if not isinstance(extra, Mapping):
        raise TypeError(f"extra must be a dict, got {type(extra).__name__}")
    try:
        # A JSON round trip normalises tuples to lists and rejects objects that would need pickling.
        text = json.dumps(dict(extra))
    except (TypeError, ValueError) as exc:
        raise TypeError(f"extra must be JSON-serialisable: {exc}") from exc
    return json.loads(text)


def _shape_problems(config: EncoderConfig, state: Mapping[str, Any], strict: bool) -> list[str]:
    """Differences between `state` and the parameters/buffers an encoder of `config` has."""
    with torch.device("meta"):
        # Meta tensors: shapes only, no memory and no init cost even for the paper config.
        reference = build_encoder(config).state_dict()
    problems = []
    missing = [k for k in reference if k not in state]
    unexpected = [k for k in state if k not in reference]
    if strict and missing:
        problems.append(f"missing keys {missing[:_MAX_LISTED]}{' ...' if len(missing) > _MAX_LISTED else ''}")
    if strict and unexpected:
        problems.append(
            f"unexpected keys {unexpected[:_MAX_LISTED]}{' ...' if len(unexpected) > _MAX_LISTED else ''}"
        )
    for key, ref in reference.items():
        value = state.get(key)
        if value is None:
            continue
        if not isinstance(value, torch.Tensor):
            problems.append(f"{key} is a {type(value).__name__}, not a tensor")
        elif tuple(value.shape) != tuple(ref.shape):
            problems.append(f"{key} has shape {tuple(value.shape)}, config needs {tuple(ref.shape)}")
        if len(problems) > _MAX_LISTED:
            break
    return problems


def save_checkpoint(
    path: str | os.PathLike[str],
    model: nn.Module,
    config: EncoderConfig,
    extra: Mapping[str, Any] | None = None,
    half: bool = False,
) -> Path:
    """Write `model`'s weights, `config` and JSON-able `extra` to `path` atomically; returns the path.

    half=True stores floating-point tensors as float16 (half the file; loading casts them back to float32).

    ValueError when the model's parameters do not fit `config` (so a file never holds a config that cannot
    load its own weights).
    """
    if not isinstance(config, EncoderConfig):
        raise TypeError(f"config must be an EncoderConfig, got {type(config).__name__}")
    model_config = getattr(model, "config", None)
    if isinstance(model_config, EncoderConfig) and model_config != config:
        raise ValueError(f"model was built with config {model_config}, not {config}")
    # Contiguous CPU copies: channels_last or CUDA tensors would otherwise be stored with their layout/device.
    state = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    if half:
        state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    problems = _shape_problems(config, state, strict=True)
    if problems:
        raise ValueError(f"model does not match config {config.name!r}: " + "; ".join(problems))
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": config.to_dict(),
        "state_dict": state,
        "extra": _json_extra(extra),
    }
    path = Path(path)
    with atomic_write(path) as f:
        torch.save(payload, f)
    return path


def read_checkpoint(path: str | os.PathLike[str], device: str | torch.device = "cpu") -> dict[str, Any]:
    """Validated raw content of a checkpoint: format, version, config (EncoderConfig), state_dict, extra."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"encoder checkpoint not found: {path}")
    if not path.is_file():
        raise CheckpointError(f"{path}: not a regular file")
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError... depending on damage
        text = str(exc)
        if "Unsupported global" in text:
            # The weights_only unpickler met a reference to a class or function: pickled code, refused.
            detail = text[text.index("Unsupported global") :].split(". ")[0]
            reason = f"it holds pickled objects, refused by weights_only=True ({detail})"
        else:
            reason = (
                f"it is corrupt, truncated or not a torch file ({type(exc).__name__}: {_first_line(text)})"
            )
        raise CheckpointError(f"{path}: cannot read encoder checkpoint: {reason}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"{path}: not a csr_ros encoder checkpoint (format {found!r}, need {FORMAT!r})")
    version = payload.get("version")
    if version != VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {version!r} is not supported (this code reads {VERSION})"
        )
    try:
        config = EncoderConfig.from_dict(payload.get("config"))
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: invalid encoder config: {exc}") from exc
    state = payload.get("state_dict")
    if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
        raise CheckpointError(f"{path}: state_dict is missing or not a dict of named tensors")
    extra = payload.get("extra", {})
    if not isinstance(extra, dict):
        raise CheckpointError(f"{path}: extra must be a dict, got {type(extra).__name__}")
    return {"format": FORMAT, "version": version, "config": config, "state_dict": state, "extra": extra}


def load_checkpoint(
    path: str | os.PathLike[str], device: str | torch.device = "cpu", strict: bool = True
) -> tuple[CSREncoder, EncoderConfig, dict[str, Any]]:
    """(encoder in eval mode on `device`, its config, extra) from a file written by `save_checkpoint`.

    The encoder is a `CSREncoder`, or the class its architecture registered in `ENCODER_MODELS` (e.g. the
    shared-trunk encoder), which has the same `features` / `forward_both` / `forward` interface.

    FileNotFoundError when the file is missing; CheckpointError for anything unusable. With strict=True (the
    default) the state_dict must have exactly the model's keys; with strict=False missing/extra keys are
    tolerated (missing ones keep their init) but shapes must still match.
    """
    content = read_checkpoint(path, device="cpu")
    config: EncoderConfig = content["config"]
    state = content["state_dict"]
    try:
        problems = _shape_problems(config, state, strict=strict)
    except ValueError as exc:  # e.g. an architecture this code does not know
        raise CheckpointError(f"{path}: {exc}") from exc
    if problems:
        raise CheckpointError(
            f"{path}: weights do not match config {config.name!r} ({config}): " + "; ".join(problems)
        )
    model = build_encoder(config)
    try:
        model.load_state_dict(state, strict=strict)
    except RuntimeError as exc:  # dtype or other mismatch the shape check cannot see
        raise CheckpointError(f"{path}: cannot load weights: {exc}") from exc
    return model.to(device).eval(), config, content["extra"]


SHIPPED_DIR = Path(__file__).resolve().parent / "weights"


SHIPPED_KINDS = ("scene", "object", "detector")


def shipped_checkpoint(kind: str) -> Path:
    """The checkpoint shipped with the package for `kind` ("scene", "object" or "detector"); see
    weights/MODEL_CARD.md."""
    if kind not in SHIPPED_KINDS:
        raise ValueError(f"kind must be one of {SHIPPED_KINDS}, got {kind!r}")
    return SHIPPED_DIR / f"{kind}.pt"


def resolve_checkpoint(path: str | os.PathLike[str] | None, kind: str) -> Path:
    """The checkpoint a `path` option names: '' (or None) means the shipped one of `kind`
    (`shipped_checkpoint`), as every checkpoint parameter and option says."""
    if kind not in SHIPPED_KINDS:
        raise ValueError(f"kind must be one of {SHIPPED_KINDS}, got {kind!r}")
    return Path(path) if path else shipped_checkpoint(kind)


def export_main(argv: list[str] | None = None) -> int:
    """`export_encoder`: copy an inference checkpoint, optionally with float16 storage (the shipped files)."""
    import argparse
    import sys

    parser = argparse.ArgumentParser(prog="export_encoder", description=export_main.__doc__.split(":", 1)[1])
    parser.add_argument("checkpoint", type=Path, help="encoder.pt written by train_encoder")
    parser.add_argument("--out", type=Path, required=True, help="where to write the copy")
    parser.add_argument("--half", action="store_true", help="store the weights as float16")
    args = parser.parse_args(argv)
    try:
        model, config, extra = load_checkpoint(args.checkpoint)
    except (FileNotFoundError, CheckpointError) as exc:
        print(f"[export_encoder] error: {exc}", file=sys.stderr)
        return 1
    out = save_checkpoint(args.out, model, config, extra, half=args.half)
    storage = "float16" if args.half else "float32"
    print(f"[export_encoder] wrote {out} ({out.stat().st_size / 1e6:.1f} MB, {storage})")
    return 0
