"""Where shipped values live, and reading them without ROS: the config dataclasses' fields (`param`,
`config_fields`, `make_config`), the shipped files (the parameter file, the sample episode) and parameter
files (ROS 2 --params-file YAML).

Every algorithm parameter has one definition: a field of a core config dataclass (`MapConfig`,
`DetectionConfig`, `ChangeConfig`), made with `param(default, description)`. The nodes declare their
parameters from those fields (`csr_ros.nodes.common.declare_config`); config/csr.yaml holds only what
overrides a default, and the plain-Python commands (benchmarks, evaluation) read the same sections here, so
a node and an in-process run of one file agree.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple, TypeVar

import yaml

C = TypeVar("C")
PARAMETER_TYPES = (bool, int, float, str)  # what a config field may hold: ROS parameters' scalar types


def param(default: Any, description: str) -> Any:
    """A config dataclass field: its shipped default and the one-line description its node declares it with
    (`ros2 param describe`, docs/nodes.md)."""
    return dataclasses.field(default=default, metadata={"description": description})


class ConfigField(NamedTuple):
    name: str
    type: type
    default: Any
    description: str


def config_fields(cls: type) -> list[ConfigField]:
    """The fields of a config dataclass, in order. TypeError for a field that is no bool/int/float/str
    parameter with a default of its type and a description (a programming error, found when a node starts
    and by the tests)."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        kind, description = hints.get(f.name), f.metadata.get("description", "")
        if kind not in PARAMETER_TYPES or type(f.default) is not kind or not description:
            raise TypeError(f"{cls.__name__}.{f.name}: a config field needs a bool/int/float/str type, a "
                            "default of that type and a description (csr_ros.config.param)")  # fmt: skip
        out.append(ConfigField(f.name, kind, f.default, description))
    return out


def coerce(name: str, value: Any, kind: type) -> Any:
    """A parameter value as its field's type: an int is a float too (YAML and `-p x:=1` write 1.0 as 1);
    ValueError for anything else that is not of the type."""
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if type(value) is not kind:
        raise ValueError(f"parameter {name} must be a {kind.__name__}, got {value!r}")
    return value


def make_config(cls: type[C], values: Mapping[str, Any]) -> C:
    """`cls` with the values of its fields found in `values` (other keys are ignored), type-checked by
    `coerce`; the dataclass validates them further."""
    known = [f for f in config_fields(cls) if f.name in values]
    return cls(**{f.name: coerce(f.name, values[f.name], f.type) for f in known})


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
