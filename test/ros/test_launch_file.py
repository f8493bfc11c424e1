"""launch/csr.launch.py (for `ros2 launch csr_ros csr.launch.py` on a native install) starts what csr_launch
starts: the same nodes, by the executables setup.py installs, with the same parameter file. `launch` is not
installable here, so the file is read (ast) and run against stand-ins of the launch API that record what it
asks for."""

from __future__ import annotations

import ast
import importlib.util
import sys
import types
from importlib.metadata import distribution
from typing import Any

import pytest

from csr_ros.config import DEFAULT_CONFIG_NAME
from csr_ros.processes import (
    OPTIONAL,
    PACE_TOPIC,
    PACED_PARAMS,
    PIPELINE,
    PLAYER,
    paced_params,
)
from test.ros_helpers import REPO_ROOT

LAUNCH_FILE = REPO_ROOT / "launch" / "csr.launch.py"
LAUNCH_API = {
    "launch": ["LaunchDescription"],
    "launch.actions": ["DeclareLaunchArgument"],
    "launch.conditions": ["IfCondition", "UnlessCondition"],
    "launch.substitutions": ["LaunchConfiguration", "PathJoinSubstitution", "PythonExpression"],
    "launch_ros.actions": ["Node"],
    "launch_ros.substitutions": ["FindPackageShare"],
}


def console_scripts() -> dict[str, str]:
    """name -> module:function of setup.py's CONSOLE_SCRIPTS."""
    tree = ast.parse((REPO_ROOT / "setup.py").read_text(encoding="utf-8"))
    assignments = [n for n in tree.body if isinstance(n, ast.Assign) and isinstance(n.targets[0], ast.Name)]
    (scripts,) = [ast.literal_eval(n.value) for n in assignments if n.targets[0].id == "CONSOLE_SCRIPTS"]
    return dict(tuple(part.strip() for part in s.split("=")) for s in scripts)


def test_the_launch_file_uses_the_standard_api_and_csr_launchs_node_lists() -> None:
    tree = ast.parse(LAUNCH_FILE.read_text(encoding="utf-8"))
    imported = {(n.module, a.name) for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names}
    assert imported == {(m, name) for m, names in LAUNCH_API.items() for name in names} | {
        ("csr_ros.config", "DEFAULT_CONFIG_NAME"),
        ("csr_ros.processes", "OPTIONAL"), ("csr_ros.processes", "PACE_TOPIC"),
        ("csr_ros.processes", "PACED_PARAMS"), ("csr_ros.processes", "player_wait_for"),
        ("csr_ros.processes", "PIPELINE"), ("csr_ros.processes", "PLAYER"),
    }  # fmt: skip
    functions = [n.name for n in tree.body if isinstance(n, ast.FunctionDef)]
    assert "generate_launch_description" in functions


class Recorded:
    """A stand-in for a launch class: keeps its arguments."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args, self.kwargs = args, kwargs

    def __repr__(self) -> str:
        return f"{type(self).__name__}{self.args}"


@pytest.fixture
def description(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """The entities of generate_launch_description(), built with stand-ins of launch and launch_ros."""
    for module, names in LAUNCH_API.items():
        fake = types.ModuleType(module)
        for name in names:
            setattr(fake, name, type(name, (Recorded,), {}))
        monkeypatch.setitem(sys.modules, module, fake)
    spec = importlib.util.spec_from_file_location("csr_launch_file", LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    result = module.generate_launch_description()
    assert type(result).__name__ == "LaunchDescription"
    return list(result.args[0])


def of_type(entities: list[Any], name: str) -> list[Any]:
    return [e for e in entities if type(e).__name__ == name]


def test_the_launch_file_starts_csr_launchs_nodes_with_the_shipped_parameter_file(description: list) -> None:
    arguments = {a.args[0]: a.kwargs for a in of_type(description, "DeclareLaunchArgument")}
    assert {"bags", "rate", "params", "pace", *OPTIONAL} <= set(arguments)
    default = arguments["params"]["default_value"]
    assert type(default).__name__ == "PathJoinSubstitution"
    share, *rest = default.args[0]
    assert (type(share).__name__, share.args) == ("FindPackageShare", ("csr_ros",))
    assert rest == ["config", DEFAULT_CONFIG_NAME]  # share/csr_ros/config/csr.yaml, as csr_launch's default

    for name, waits in PACED_PARAMS.items():
        twins = [n.kwargs for n in of_type(description, "Node") if n.kwargs["executable"] == name]
        # One of the two runs: the live one unless paced, the paced one (longer waits) if paced.
        assert sorted(type(b["condition"]).__name__ for b in twins) == ["IfCondition", "UnlessCondition"]
        paced = next(b for b in twins if type(b["condition"]).__name__ == "IfCondition")
        assert paced["parameters"][1] == waits
    nodes = {n.kwargs["executable"]: n.kwargs for n in of_type(description, "Node")}
    assert set(nodes) == {*PIPELINE, *OPTIONAL, PLAYER}  # what csr_launch can start (sim_robot aside)
    scripts = console_scripts()
    for name, node in nodes.items():
        assert node["package"] == "csr_ros" and scripts[name] == f"csr_ros.nodes.{name}:main"
        first = node["parameters"][0]  # every node gets the parameter file, as csr_launch gives it
        assert (type(first).__name__, first.args) == ("LaunchConfiguration", ("params",)), name
        if name in OPTIONAL:
            assert node["condition"].args[0].args == (name,)
    player = nodes[PLAYER]["parameters"][1]
    assert {"bags", "rate", "wait_for", "pace_topic", "max_in_flight"} == set(player)
    assert player["wait_for"] == [
        "/camera/image_raw/compressed=2", "/camera/camera_info=1",
        "/camera/depth/image_raw/compressedDepth=1", "/camera/pose=1", "/agent/step=3",
    ]  # fmt: skip
    assert PACE_TOPIC in player["pace_topic"].args[0]


def test_the_launch_file_is_installed_to_share_csr_ros_launch() -> None:
    installed = [str(f) for f in distribution("csr_ros").files or []]
    assert any(f.endswith("share/csr_ros/launch/csr.launch.py") for f in installed), "make setup installs it"


def test_csr_launch_gives_paced_nodes_longer_waits_unless_told_otherwise() -> None:
    assert paced_params("graph_builder", 0) == [] and paced_params("planner", 2) == []
    assert paced_params("graph_builder", 2) == ["pair_timeout_s:=120.0"]
    assert paced_params("detector", 2) == ["depth_wait_s:=5.0"]
    assert paced_params("graph_builder", 2, ["pair_timeout_s:=3.0"]) == []  # the user's --set wins
    for node, waits in PACED_PARAMS.items():  # each is a parameter the node declares
        source = (REPO_ROOT / "csr_ros" / "nodes" / f"{node}.py").read_text(encoding="utf-8")
        assert all(f'declare(self, "{name}"' in source for name in waits), (node, waits)
