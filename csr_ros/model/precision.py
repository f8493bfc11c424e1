"""Whether bf16 autocast is fast here, and what a bf16 setting of "auto" means on this machine.

bf16 pays only where the hardware computes in it: CUDA GPUs that support it, and CPUs with AMX or
AVX512-BF16. Elsewhere (an AVX2-only CPU, say) PyTorch emulates bf16 and falls back to slow convolution
kernels: the shipped encoders ran 6.4x slower in bf16 than in fp32 on an AVX2 AMD EPYC (docs/benchmarks.md).
"""

from __future__ import annotations

import torch

__all__ = ["AUTO", "cpu_flags", "fast_bf16", "resolve_bf16"]

AUTO = "auto"
_CPU_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_flags() -> set[str]:
    """The CPU feature flags of /proc/cpuinfo (empty where there is none)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def fast_bf16(device: str | torch.device = "cpu") -> bool:
    """True where bf16 autocast runs on native hardware: a CUDA device with bf16, or a CPU with AMX or
    AVX512-BF16 (asked of torch, else of /proc/cpuinfo)."""
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    probes = [
        getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    ]
    if all(callable(p) for p in probes):
        return any(bool(p()) for p in probes)
    return bool(cpu_flags() & set(_CPU_BF16_FLAGS))


def resolve_bf16(value: bool | str, device: str | torch.device = "cpu") -> bool:
    """A bf16 setting as a bool: True / False as given, "auto" = `fast_bf16(device)`. ValueError otherwise."""
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.strip().lower() == AUTO:
        return fast_bf16(device)
    raise ValueError(f"bf16 must be true, false or {AUTO!r}, got {value!r}")
