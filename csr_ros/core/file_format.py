"""The header check every csr_ros file kind shares: its format name and its version."""

from __future__ import annotations

import os
from typing import Any


def check_format(
    header: object, name: str, version: int, what: str, path: str | os.PathLike[str], error: type[Exception]
) -> dict[str, Any]:
    """`header` when it is a dict naming format `name` at `version`; else `error` saying what the file is."""
    if not isinstance(header, dict) or header.get("format") != name:
        found = header.get("format") if isinstance(header, dict) else type(header).__name__
        raise error(f"{path} is not a csr_ros {what} (format {found!r})")
    if header.get("version") != version:
        found = header.get("version")
        raise error(f"{path} has {what} version {found!r}; this csr_ros reads version {version}")
    return header
