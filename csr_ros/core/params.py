"""The core's config dataclass fields: each algorithm parameter's one definition (`param(default,
description)`), read back as typed fields (`config_fields`) and filled from parameter values (`make_config`).

The nodes declare their parameters from these fields (`csr_ros.nodes.common.declare_config`); config/csr.yaml
holds only what overrides a default, and the plain-Python commands read the same sections
(`csr_ros.config.load_node_params`), so a node and an in-process run of one file agree. No ROS, no files.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping
from typing import Any, NamedTuple, TypeVar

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
                            "default of that type and a description (csr_ros.core.params.param)")  # fmt: skip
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
