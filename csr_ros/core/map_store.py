"""Saved maps confined to one directory: a map is a *name* there, never a path (docs/security.md).

A name is 1-200 characters of letters, digits, `_`, `-` and `.`, not starting with `.`: no separator, no
`..`, no absolute path. The map directory is created 0700 and every map written 0600. A file that is a
symlink, not a regular file, read-only or not a graph file of ours is never replaced; loading gives one
error, "no such map", for a name that is missing or is anything but a graph file of ours, so a caller learns
nothing about what else exists. Autosave file names (`slot_path`) are an injective encoding of the episode
id instead.
"""

from __future__ import annotations

import json
import os
import re
import stat
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from csr_ros.atomic_file import atomic_write
from csr_ros.core.persistence import DEFAULT_MAX_BYTES, FORMAT_NAME, GraphFileError, write_graphs
from csr_ros.core.phase_map import PhaseMap, load_phase_map, phase_map_graphs
from csr_ros.core.types import Phase

MAP_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,199}")
SUFFIX = ".npz"
TEMP_GLOB = ".*.tmp"  # what an interrupted atomic write leaves (csr_ros.atomic_file, MapStore.save)
_SAFE = re.compile(r"[A-Za-z0-9_-]")
_CHUNK = 200  # characters of an encoded id per path component (a component holds at most 255 bytes)
PATH_MAX = 4000  # Linux refuses paths of 4096 bytes or more


class MapNameError(ValueError):
    """A map name that is not a plain name inside the map directory, or a map that may not be replaced."""


class NoSuchMapError(GraphFileError):
    """The one answer for a name with no graph file of ours behind it, whatever is on disk."""


def encode_id(episode_id: str) -> str:
    """An injective, file-safe encoding of an episode id: letters, digits, `_` and `-` stay, every other
    character becomes `~XX` per UTF-8 byte, '' becomes `~`; longer than 200 characters it is split into
    directories of 200. So `a/b` and `a_b`, `''` and `ü`, and ids of any length never share a file."""
    text = "".join(
        ch if _SAFE.fullmatch(ch) else "".join(f"~{b:02X}" for b in ch.encode("utf-8", "surrogatepass"))
        for ch in episode_id
    )
    text = text or "~"
    return "/".join(text[i : i + _CHUNK] for i in range(0, len(text), _CHUNK))


def encoded_length(id_bytes: int) -> int:
    """The longest `encode_id` of an id of `id_bytes` UTF-8 bytes (every byte escaped, plus separators)."""
    return 3 * id_bytes + 3 * id_bytes // _CHUNK + 1


def slot_path(root: Path, episode_id: str, phase: int, suffix: str = SUFFIX) -> Path:
    """The autosave file of one (episode, phase) under `root`."""
    return root / f"{encode_id(episode_id)}.{Phase(phase).name.lower()}{suffix}"


def remove_orphan_temporaries(root: Path) -> list[Path]:
    """Delete the temporary files interrupted writes left under `root` (nothing else writes `.*.tmp`)."""
    removed = []
    for path in root.rglob(TEMP_GLOB):
        if path.is_file() and not path.is_symlink():
            path.unlink(missing_ok=True)
            removed.append(path)
    return removed


def is_graph_file(path: Path) -> bool:
    """Whether `path` is a regular file (not a symlink) holding a graph file of ours (per its meta.json)."""
    try:
        if not stat.S_ISREG(os.lstat(path).st_mode):
            return False
        with zipfile.ZipFile(path) as archive:
            info = archive.getinfo("meta.json.npy")
            if info.file_size > 1024 * 1024:
                return False
            with archive.open(info) as handle:
                raw = np.lib.format.read_array(handle, allow_pickle=False)
        meta = json.loads(raw.tobytes().decode("utf-8"))
        return isinstance(meta, dict) and meta.get("format") == FORMAT_NAME
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return False


class MapStore:
    """Save and load phase maps by name inside `root` (created 0700)."""

    def __init__(self, root: str | os.PathLike[str], max_bytes: int = DEFAULT_MAX_BYTES) -> None:
        self.root = Path(root).resolve()
        self.root.mkdir(mode=0o700, parents=True, exist_ok=True)
        self.max_bytes = max_bytes

    def path(self, name: str) -> Path:
        """The file of map `name` (the `.npz` suffix optional); MapNameError for anything but a plain name."""
        if not MAP_NAME.fullmatch(name):
            raise MapNameError(
                f"map name {name[:80]!r} refused: 1-200 letters, digits, '_', '-' or '.', not starting "
                "with '.' (a name inside map_dir, not a path)"
            )
        return self.root / (name if name.endswith(SUFFIX) else name + SUFFIX)

    def save(self, name: str, phase_map: PhaseMap, info: dict[str, Any]) -> Path:
        """Write map `name` (mode 0600, atomically). MapNameError when the name is not plain or when a file of
        that name exists that is not a writable graph file of ours (it is left as it is)."""
        path = self.path(name)
        if os.path.lexists(path):
            mode = os.lstat(path).st_mode
            if not is_graph_file(path) or not mode & stat.S_IWUSR:
                raise MapNameError(f"map {name!r} exists but is not a writable graph file of ours; kept")
        scene, state, header = phase_map_graphs(phase_map, info)
        with atomic_write(path, file_mode=0o600) as handle:
            write_graphs(handle, scene, state, header)
        return path

    def load(self, name: str) -> tuple[PhaseMap, dict[str, Any]]:
        """Map `name`: NoSuchMapError for a missing name or anything but a graph file of ours; GraphFileError
        for a graph file of ours whose content fails the checks (too big, inconsistent, out of range)."""
        path = self.path(name)
        if not is_graph_file(path):
            raise NoSuchMapError(f"no such map: {name!r}")
        return load_phase_map(path, self.max_bytes)
