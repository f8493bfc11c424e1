"""Saving and loading scene graphs and state graphs without pickle.

A graph file is one uncompressed ``.npz`` archive: the numeric arrays of the scene graph under ``scene/``,
those of the state graph under ``state/``, and one JSON document (``meta.json``, stored as a uint8 array) with
the format name, the format version and each graph's metadata. Loading uses ``allow_pickle=False``, so a file
can hold numbers and text only. Writes go to a temporary file in the same directory that is then renamed over
the target, so a crash or a failed write never leaves a half-written file or destroys the previous one.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from csr_ros.atomic_file import atomic_write
from csr_ros.core.file_format import check_format
from csr_ros.core.scene_graph import SceneGraph
from csr_ros.core.state_graph import StateGraph

FORMAT_NAME = "csr_ros.graphs"
FORMAT_VERSION = 1
_META_KEY = "meta.json"
_SCENE_PREFIX = "scene/"
_STATE_PREFIX = "state/"


# What a graph file may decompress to, all members together, unless the caller says otherwise. A 2,000-node
# graph is about 8 MB; a zip bomb of a few MB can declare gigabytes.
DEFAULT_MAX_BYTES = 256 * 1024 * 1024
_MAX_MEMBERS = 256


class GraphFileError(ValueError):
    """A graph file is corrupt, truncated, of another format or of an unsupported version."""


@dataclass
class GraphFile:
    """The contents of a graph file. Either graph may be absent; ``info`` is free-form JSON metadata."""

    scene_graph: SceneGraph | None = None
    state_graph: StateGraph | None = None
    info: dict[str, Any] = field(default_factory=dict)


def save_graphs(
    path: str | os.PathLike[str],
    scene_graph: SceneGraph | None = None,
    state_graph: StateGraph | None = None,
    info: dict[str, Any] | None = None,
) -> Path:
    """Atomically write a scene graph and/or a state graph to ``path``; returns the path written."""
    path = Path(path)
    # The previous file at `path`, if any, stays untouched unless the whole write succeeds.
    with atomic_write(path) as handle:
        write_graphs(handle, scene_graph, state_graph, info)
    return path


def write_graphs(
    handle: IO[bytes],
    scene_graph: SceneGraph | None = None,
    state_graph: StateGraph | None = None,
    info: dict[str, Any] | None = None,
) -> None:
    """Write the graph file of :func:`save_graphs` to an open binary file."""
    np.savez(handle, **graph_file_arrays(scene_graph, state_graph, info))


def graph_file_arrays(
    scene_graph: SceneGraph | None = None,
    state_graph: StateGraph | None = None,
    info: dict[str, Any] | None = None,
) -> dict[str, np.ndarray]:
    """The members of a graph file, copies that no later change of the graphs touches: what
    :func:`save_arrays` writes, in another thread if need be."""
    if scene_graph is None and state_graph is None:
        raise ValueError("save_graphs needs a scene graph, a state graph or both")
    meta: dict[str, Any] = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "info": dict(info or {})}
    arrays: dict[str, np.ndarray] = {}
    if scene_graph is not None:
        scene_meta, scene_arrays = scene_graph.to_arrays()
        meta["scene_graph"] = scene_meta
        arrays.update({_SCENE_PREFIX + k: v for k, v in scene_arrays.items()})
    if state_graph is not None:
        state_meta, state_arrays = state_graph.to_arrays()
        meta["state_graph"] = state_meta
        arrays.update({_STATE_PREFIX + k: v for k, v in state_arrays.items()})
    try:
        meta_bytes = json.dumps(meta, allow_nan=False, sort_keys=True).encode("utf-8")
    except (TypeError, ValueError) as exc:
        raise ValueError(f"graph metadata is not plain JSON: {exc}") from exc
    arrays[_META_KEY] = np.frombuffer(meta_bytes, dtype=np.uint8)
    return arrays


def save_arrays(path: str | os.PathLike[str], arrays: dict[str, np.ndarray]) -> Path:
    """Atomically write the members of :func:`graph_file_arrays` as a graph file at ``path``."""
    path = Path(path)
    with atomic_write(path) as handle:
        np.savez(handle, **arrays)
    return path


def check_archive(path: str | os.PathLike[str], max_bytes: int = DEFAULT_MAX_BYTES) -> None:
    """GraphFileError unless `path` is a zip archive whose members, as its directory and each member's .npy
    header declare them, decompress to at most `max_bytes` together: checked before anything is inflated."""
    total = 0
    try:
        with zipfile.ZipFile(path) as archive:
            members = archive.infolist()
            if len(members) > _MAX_MEMBERS:
                raise GraphFileError(f"{path} has {len(members)} members, over {_MAX_MEMBERS}")
            total = sum(m.file_size for m in members)
            if total > max_bytes:
                raise GraphFileError(f"{path} decompresses to {total} bytes, over the limit of {max_bytes}")
            for member in members:
                with archive.open(member) as handle:
                    fmt = np.lib.format
                    version = fmt.read_magic(handle)
                    read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
                    shape, _, dtype = read(handle)
                size = float(np.prod(shape, dtype=np.float64)) * dtype.itemsize
                if dtype.hasobject or size > member.file_size:
                    raise GraphFileError(f"{path}: member {member.filename} declares more data than it holds")
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError) as exc:
        if isinstance(exc, GraphFileError):
            raise
        raise GraphFileError(f"{path} is not a readable graph file (corrupt or truncated?): {exc}") from exc


def load_graphs(path: str | os.PathLike[str], max_bytes: int = DEFAULT_MAX_BYTES) -> GraphFile:
    """Read a file written by :func:`save_graphs`.

    Raises FileNotFoundError when the file does not exist and GraphFileError (a ValueError) when it is not a
    valid graph file of a supported version, or would decompress to more than `max_bytes` (checked from the
    zip directory and the array headers before reading).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"graph file not found: {path}")
    check_archive(path, max_bytes)
    try:
        with np.load(path, allow_pickle=False) as archive:
            # Reading every member checks each one's CRC, so truncation and bit rot are caught here.
            arrays = {name: archive[name] for name in archive.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as exc:
        raise GraphFileError(f"{path} is not a readable graph file (corrupt or truncated?): {exc}") from exc

    if _META_KEY not in arrays:
        raise GraphFileError(f"{path} has no {_META_KEY}: not a csr_ros graph file")
    try:
        meta = json.loads(arrays.pop(_META_KEY).tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise GraphFileError(f"{path}: {_META_KEY} is not valid JSON: {exc}") from exc
    check_format(meta, FORMAT_NAME, FORMAT_VERSION, "graph file", path, GraphFileError)

    result = GraphFile(info=dict(meta.get("info") or {}))
    try:
        if "scene_graph" in meta:
            result.scene_graph = SceneGraph.from_arrays(meta["scene_graph"], _strip(arrays, _SCENE_PREFIX))
        if "state_graph" in meta:
            result.state_graph = StateGraph.from_arrays(meta["state_graph"], _strip(arrays, _STATE_PREFIX))
    except (ValueError, KeyError, TypeError) as exc:
        raise GraphFileError(f"{path}: inconsistent graph contents: {exc}") from exc
    return result


def _strip(arrays: dict[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    return {k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)}
