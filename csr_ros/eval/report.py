"""Helpers shared by the benchmark and evaluation commands: the machine, argument types, aligned tables."""

from __future__ import annotations

import argparse
import json
import os
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def cpu_name() -> str:
    """The CPU's model name (/proc/cpuinfo), else what platform knows."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> str:
    """One line naming the machine a number was measured on."""
    return f"{cpu_name()}, {platform.machine()}, {os.cpu_count()} cores, CPU only (no GPU)"


def positive_int_list(text: str) -> list[int]:
    """argparse type for "5,10,15": comma-separated positive integers."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from exc
    if not values or any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def checkpoint_option(text: str) -> str:
    """argparse type of a checkpoint option: '' (the shipped one) or an existing file."""
    if text and not Path(text).is_file():
        raise argparse.ArgumentTypeError(f"no checkpoint file {text}")
    return text


def format_table(head: Sequence[str], lines: Sequence[Sequence[str]]) -> str:
    """Right-aligned columns under a header and a rule."""
    widths = [max(len(h), *(len(line[i]) for line in lines)) if lines else len(h) for i, h in enumerate(head)]
    fmt = "  ".join(f"{{:>{w}}}" for w in widths)
    out = [fmt.format(*head), fmt.format(*("-" * w for w in widths))]
    out += [fmt.format(*line) for line in lines]
    return "\n".join(out)


def write_json(path: str | Path | None, payload: dict[str, Any]) -> None:
    """A benchmark's --json output (nothing without a path)."""
    if path is not None:
        Path(path).write_text(json.dumps(payload, indent=2, default=list), encoding="utf-8")
