"""Each node's declared parameter defaults agree with config/csr.yaml, so a node run without --params-file
behaves like the documented configuration (a calibrated threshold changed in one place only would drift)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import yaml

from csr_ros.config import default_config_path, load_node_params

NODES = Path(__file__).resolve().parents[2] / "csr_ros" / "nodes"


COMPUTED = object()


def declared_defaults(source: str) -> tuple[str, dict[str, object]]:
    """(node name, {parameter: literal default}) of the `declare(self, name, default, ...)` calls."""
    tree = ast.parse(source)
    name, defaults = "", {}
    for call in ast.walk(tree):
        if not isinstance(call, ast.Call):
            continue
        func = call.func
        if isinstance(func, ast.Attribute) and func.attr == "__init__" and call.args:
            # the node's name is the first argument of super().__init__
            is_super = isinstance(func.value, ast.Call) and getattr(func.value.func, "id", "") == "super"
            if is_super and isinstance(call.args[0], ast.Constant) and isinstance(call.args[0].value, str):
                name = call.args[0].value
        if isinstance(func, ast.Name) and func.id == "declare" and len(call.args) >= 3:
            try:
                defaults[ast.literal_eval(call.args[1])] = ast.literal_eval(call.args[2])
            except ValueError:  # a computed default: recorded as such, so a test can say so
                defaults[ast.literal_eval(call.args[1])] = COMPUTED
    return name, defaults


NODE_FILES = sorted(p for p in NODES.glob("*.py") if "super().__init__(" in p.read_text(encoding="utf-8"))


@pytest.mark.parametrize("path", NODE_FILES, ids=lambda p: p.stem)
def test_declared_defaults_match_the_shipped_parameter_file(path: Path) -> None:
    name, defaults = declared_defaults(path.read_text(encoding="utf-8"))
    assert name, f"{path.name}: no node name found"
    configured = load_node_params(name)
    for key, value in configured.items():
        assert key in defaults, f"config/csr.yaml sets {name}.{key}, which the node does not declare"
        assert defaults[key] is not COMPUTED, f"{name}.{key}: a computed default, compare it by hand"
        # rclpy refuses a float file value for an int parameter and the reverse, so the type must match too.
        declared = defaults[key]
        assert (declared, type(declared)) == (value, type(value)), (
            f"{name}.{key}: declared {declared!r}, config/csr.yaml {value!r}"
        )


def test_every_section_of_the_parameter_file_is_a_node() -> None:
    names = {declared_defaults(p.read_text(encoding="utf-8"))[0] for p in NODE_FILES}
    sections = set(yaml.safe_load(default_config_path().read_text(encoding="utf-8")))
    assert sections and sections <= names, f"sections that are no node: {sorted(sections - names)}"


def test_a_drifted_default_is_found() -> None:
    source = 'class N:\n    def __init__(self):\n        super().__init__("graph_builder")\n' \
        '        declare(self, "match_threshold", 0.5, "M_CSR")\n'  # fmt: skip
    name, defaults = declared_defaults(source)
    assert name == "graph_builder" and defaults == {"match_threshold": 0.5}
    assert load_node_params(name)["match_threshold"] != 0.5
