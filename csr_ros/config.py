"""The shipped files (the parameter file, the sample episode) and reading parameter files (ROS 2
--params-file YAML) without ROS.

Every algorithm parameter has one definition: a field of a core config dataclass (`MapConfig`,
`DetectionConfig`, `ChangeConfig`; `csr_ros.core.params`). config/csr.yaml holds only what overrides a
default, and the plain-Python commands (benchmarks, evaluation) read its sections here.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import yaml

DEFAULT_CONFIG_NAME = "csr.yaml"


def default_config_path() -> Path:
    """config/csr.yaml of the source checkout when run from one, else the installed share/csr_ros copy."""
    source_tree = Path(__file__).resolve().parent.parent / "config" / DEFAULT_CONFIG_NAME
    if source_tree.is_file():
        return source_tree
    installed = Path(sys.prefix) / "share" / "csr_ros" / "config" / DEFAULT_CONFIG_NAME
    if installed.is_file():
        return installed
    raise FileNotFoundError(f"no {DEFAULT_CONFIG_NAME} in {source_tree.parent} or {installed.parent}")


def default_episode() -> Path:
    """The shipped episode: ./bags/room200000 (a checkout), else the installed share/csr_ros/bags copy."""
    candidates = [
        Path.cwd() / "bags" / "room200000",
        Path(__file__).resolve().parents[1] / "bags" / "room200000",
        Path(sys.prefix) / "share" / "csr_ros" / "bags" / "room200000",
    ]
    for path in candidates:
        if (path / "walkthrough").is_dir():
            return path
    return candidates[-1]


def load_node_params(node_name: str, path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """The ``ros__parameters`` of one node's section in a params file (default: the shipped csr.yaml)."""
    path = Path(path) if path is not None else default_config_path()
    try:
        document = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"parameter file not found: {path}") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"{path} is not valid YAML: {exc}") from exc
    if not isinstance(document, dict):
        raise ValueError(f"{path}: expected a mapping of node names at the top level")
    section = document.get(node_name)
    if section is None:
        return {}
    params = section.get("ros__parameters") if isinstance(section, dict) else None
    if not isinstance(params, dict):
        raise ValueError(f"{path}: section {node_name!r} has no ros__parameters mapping")
    return dict(params)
