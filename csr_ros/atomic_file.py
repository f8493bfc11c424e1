"""Atomic file writes: write to a temporary file beside the target, fsync, then rename over it.

Readers see either the previous file or the complete new one, never a half-written file, and a failed
write leaves the previous file untouched. Used for graph files, checkpoints, training state, datasets and
episode metadata.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any


def _default_mode() -> int:
    # mkstemp creates files 0600; give the final file the usual umask-derived permissions instead.
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


@contextmanager
def atomic_write(
    path: str | os.PathLike[str], mode: str = "wb", file_mode: int | None = None, **open_kwargs: Any
) -> Iterator[IO[Any]]:
    """Context manager yielding a file object for `path` that is renamed into place on success (permissions
    `file_mode`, default what the umask gives a new file). The rename replaces the name, never follows a
    link."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **open_kwargs) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, _default_mode() if file_mode is None else file_mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
