"""bf16 "auto": bf16 autocast only where the hardware has it (an AVX2-only CPU emulates it, several times
slower than fp32)."""

from __future__ import annotations

import pytest
import torch

from csr_ros.model import precision
from csr_ros.model.encoder import CSREncoder, get_config
from csr_ros.model.inference import FrameEncoder
from csr_ros.model.precision import fast_bf16, resolve_bf16
from csr_ros.training.moco import TrainConfig


def test_explicit_settings_are_kept_and_auto_asks_the_hardware() -> None:
    assert resolve_bf16(True) is True and resolve_bf16(False) is False
    assert resolve_bf16("auto") is fast_bf16("cpu") and resolve_bf16(" AUTO ") is fast_bf16("cpu")
    for bad in ("yes", "", None, 1):
        with pytest.raises(ValueError, match="bf16 must be"):
            resolve_bf16(bad)  # type: ignore[arg-type]


def test_the_cpu_answer_agrees_with_the_cpu_flags() -> None:
    flags = precision.cpu_flags()
    if not flags:
        pytest.skip("no /proc/cpuinfo flags here")
    assert fast_bf16("cpu") == bool(flags & {"amx_bf16", "avx512_bf16"})


def test_without_torch_probes_the_flags_decide(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delattr(torch.cpu, "_is_amx_tile_supported", raising=False)
    monkeypatch.setattr(precision, "cpu_flags", lambda: {"avx2", "amx_bf16"})
    assert fast_bf16("cpu") is True
    monkeypatch.setattr(precision, "cpu_flags", lambda: {"avx2", "fma"})
    assert fast_bf16("cpu") is False
    assert fast_bf16("meta") is False


def test_frame_encoder_and_trainer_resolve_auto() -> None:
    tiny = get_config("tiny")
    encoder = FrameEncoder(CSREncoder(tiny), CSREncoder(tiny), bf16="auto")
    assert encoder.bf16 is fast_bf16("cpu") and encoder.channels_last is encoder.bf16
    assert FrameEncoder(CSREncoder(tiny), CSREncoder(tiny), bf16=True).bf16 is True
    assert TrainConfig().bf16 == "auto" and TrainConfig(bf16=False).bf16 is False
    with pytest.raises(ValueError, match="bf16 must be"):
        TrainConfig(bf16="sometimes")
    with pytest.raises(ValueError, match="bf16 must be"):
        FrameEncoder(CSREncoder(tiny), CSREncoder(tiny), bf16="fast")
