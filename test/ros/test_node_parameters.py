"""Every shipped value has one home: the core's config dataclasses hold the algorithm parameters' defaults,
the nodes declare them from there (nodes.common.declare_config), config/csr.yaml only overrides, and a
parameter a node does not declare (a typo) is named in a warning instead of being ignored in silence."""

from __future__ import annotations

import importlib
import re
from collections.abc import Iterator
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import pytest
import yaml

from csr_ros.config import load_node_params
from csr_ros.core.change_detection import ChangeConfig, ChangeGeometry
from csr_ros.core.detections import DetectionConfig
from csr_ros.core.params import config_fields, make_config, param
from csr_ros.core.phase_map import GEOMETRY_FIELDS, MapConfig
from csr_ros.core.scene_graph import GeometricMatching
from csr_ros.pipeline import load_pipeline_configs
from csr_ros.processes import OPTIONAL, PIPELINE, PLAYER
from test.ros_helpers import PARAMS, REPO_ROOT, node_command, processes

CONFIGS = {"detector": DetectionConfig, "graph_builder": MapConfig, "change_detector": ChangeConfig}
NODES = (PLAYER, *PIPELINE, *OPTIONAL, "sim_robot")
BAG = REPO_ROOT / "bags" / "room200000" / "walkthrough"
RCLPY_PARAMETERS = ("use_sim_time", "start_type_description_service")  # every rclpy node has them


@pytest.fixture
def isolated_domain(monkeypatch: pytest.MonkeyPatch, worker_domain_id: int) -> None:
    monkeypatch.setenv("ROS_DOMAIN_ID", str(worker_domain_id))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


@pytest.fixture
def ros_node(isolated_domain: None) -> Iterator[Any]:
    """make(overrides) -> a bare rclpy node in its own context, given those parameter values at start-up."""
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    context = Context()
    rclpy.init(context=context)
    made = []

    def make(**overrides: Any) -> Node:
        given = [Parameter(k, value=v) for k, v in overrides.items()]
        made.append(Node(f"params_test_{len(made)}", context=context, parameter_overrides=given))
        return made[-1]

    try:
        yield make
    finally:
        for node in made:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_every_config_field_is_a_typed_described_parameter() -> None:
    for cls in CONFIGS.values():
        for f in config_fields(cls):
            assert f.description and type(f.default) is f.type, (cls.__name__, f)

    @dataclass(frozen=True)
    class Undescribed:
        threshold: float = 0.5

    @dataclass(frozen=True)
    class Mistyped:
        area: float = param(200, "an int default for a float field")

    for cls in (Undescribed, Mistyped):
        with pytest.raises(TypeError, match="a config field needs"):
            config_fields(cls)


def test_the_flat_configs_carry_their_cores_fields_and_defaults() -> None:
    # ChangeConfig is a ChangeGeometry; MapConfig flattens GeometricMatching (its threshold renamed).
    assert ChangeConfig().geometry() == ChangeGeometry()
    assert ChangeConfig(use_geometry=False).geometry() is None
    assert set(GEOMETRY_FIELDS) == {f.name for f in fields(GeometricMatching)}
    assert MapConfig().geometry() == GeometricMatching()
    changed = MapConfig(geometric_match_threshold=0.3, gate_m=0.2).geometry()
    assert (changed.match_threshold, changed.gate_m) == (0.3, 0.2)
    # The shipped M_CSR threshold, calibrated for the shipped encoder (not the paper's 0.5).
    assert MapConfig().match_threshold == 0.65


def test_declare_config_declares_every_field_with_its_default_type_and_description(ros_node: Any) -> None:
    from rclpy.parameter import Parameter

    node = ros_node(match_threshold=1, averaging="mean")  # an int for a float field: YAML writes 1.0 as 1
    config = declare_config_of(node, MapConfig)
    assert config == MapConfig(match_threshold=1.0, averaging="mean")
    assert type(config.match_threshold) is float
    assert node.get_parameter("match_threshold").type_ == Parameter.Type.DOUBLE
    for f in config_fields(MapConfig):
        assert node.describe_parameter(f.name).description == f.description
    assert node.get_parameter("gate_m").value == GeometricMatching().gate_m


@pytest.mark.parametrize(
    ("given", "message"),
    [
        ({"averaging": 3}, "parameter averaging must be a str, got 3"),
        ({"use_geometry": "yes"}, "parameter use_geometry must be a bool"),
        ({"match_threshold": 2.0}, "match_threshold must be finite and in"),  # refused by the dataclass
    ],
)
def test_declare_config_refuses_a_bad_value_with_its_name(ros_node: Any, given: dict, message: str) -> None:
    with pytest.raises(ValueError, match=re.escape(message)):
        declare_config_of(ros_node(**given), MapConfig)


def test_a_parameter_no_one_declares_is_found(ros_node: Any) -> None:
    from csr_ros.nodes.common import declare, undeclared_parameters

    node = ros_node(reach_m=2, reach_mm=2.0)
    assert declare(node, "reach_m", 1.5, "reach") == 2.0
    assert undeclared_parameters(node) == ["reach_mm"]


def declare_config_of(node: Any, cls: type) -> Any:
    from csr_ros.nodes.common import declare_config

    return declare_config(node, cls)


def test_the_plain_python_commands_read_the_same_types(tmp_path: Path) -> None:
    assert load_pipeline_configs() == (DetectionConfig(), MapConfig(), ChangeConfig())
    assert make_config(DetectionConfig, {"min_area": 100, "depth_wait_s": 0.5}).min_area == 100.0
    with pytest.raises(ValueError, match="parameter max_detections must be a int, got 20.0"):
        make_config(DetectionConfig, {"max_detections": 20.0})


# ------------------------------------------------------------------------ the nodes, built in this process


def node_class(name: str) -> type:
    from rclpy.node import Node

    module = importlib.import_module(f"csr_ros.nodes.{name}")
    (cls,) = [c for c in vars(module).values()
              if isinstance(c, type) and issubclass(c, Node) and c.__module__ == module.__name__]  # fmt: skip
    return cls


@pytest.fixture(scope="module")
def shipped_nodes(worker_domain_id: int, tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    """{node: {parameter: value}} of every node built as its executable builds it, with the shipped
    parameter file (and a bag for the bag_player, which needs one), plus {"undeclared": {node: names}}."""
    import os

    import rclpy

    from csr_ros.nodes.common import undeclared_parameters

    bag = tmp_path_factory.mktemp("params") / "bag.yaml"
    bag.write_text(f"{PLAYER}:\n  ros__parameters:\n    bags: [{BAG}]\n")
    saved = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
    os.environ.update(ROS_DOMAIN_ID=str(worker_domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    rclpy.init(args=["test", "--ros-args", "--params-file", str(PARAMS), "--params-file", str(bag)])
    out: dict[str, dict[str, Any]] = {"undeclared": {}}
    try:
        for name in NODES:
            node = node_class(name)()
            out[name] = {n: p.value for n, p in node._parameters.items()}
            out["undeclared"][name] = undeclared_parameters(node)
            if callable(close := getattr(node, "close", None)):
                close()
            node.destroy_node()
    finally:
        rclpy.shutdown()
        for k, v in saved.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)
    return out


def test_every_key_of_the_parameter_file_is_declared_by_its_node(shipped_nodes: dict) -> None:
    document = yaml.safe_load(PARAMS.read_text(encoding="utf-8"))
    assert set(document) <= set(NODES), f"sections that are no node: {sorted(set(document) - set(NODES))}"
    for section in document:
        for key in load_node_params(section):
            assert key in shipped_nodes[section], f"config/csr.yaml sets {section}.{key}: not declared"
    assert not any(shipped_nodes["undeclared"].values()), shipped_nodes["undeclared"]


def test_each_node_declares_its_config_as_shipped(shipped_nodes: dict) -> None:
    for name, cls in CONFIGS.items():
        shipped = make_config(cls, load_node_params(name))
        declared = {f.name: shipped_nodes[name][f.name] for f in config_fields(cls)}
        assert cls(**declared) == shipped, name


def documented_parameters() -> dict[str, dict[str, Any]]:
    """{node: {parameter: default}} of the parameter tables of docs/nodes.md (defaults read as YAML)."""
    tables: dict[str, dict[str, Any]] = {}
    section = None
    for line in (REPO_ROOT / "docs" / "nodes.md").read_text(encoding="utf-8").splitlines():
        if line.startswith("## "):
            section = line[3:].strip()
        elif section and (row := re.match(r"\| `(\w+)` \| ([^|]*) \|", line)):
            tables.setdefault(section, {})[row[1]] = yaml.safe_load(row[2].strip())
    return tables


def test_the_parameter_tables_of_the_docs_are_the_declared_defaults(shipped_nodes: dict) -> None:
    documented = documented_parameters()
    for name in NODES:
        declared = {k: v for k, v in shipped_nodes[name].items() if k not in RCLPY_PARAMETERS}
        table = documented.get(name, {})
        assert set(table) == set(declared), (name, sorted(set(table) ^ set(declared)))
        overridden = set(load_node_params(name)) | ({"bags"} if name == PLAYER else set())
        for key, value in declared.items():
            if key not in overridden:
                value = [] if value is None else value  # an unset list parameter (`declare` reads it as [])
                value = list(value) if isinstance(value, tuple) else value
                assert (table[key], type(table[key])) == (value, type(value)), f"docs/nodes.md {name}.{key}"


# ------------------------------------------------------------------------ a real node process


def test_a_node_names_the_parameters_it_does_not_declare_in_one_line(
    ros_env: dict[str, str], tmp_path: Path
) -> None:
    typo = tmp_path / "typo.yaml"
    typo.write_text("planner:\n  ros__parameters:\n    reach_mm: 2.0\n    reach_m: 2\n"
                    "/**:\n  ros__parameters:\n    verbose: true\n")  # fmt: skip
    with processes(ros_env, tmp_path) as start:
        proc = start("planner", node_command("planner", params_file=typo))
        proc.wait_for_log(r"-> csr/plan")
        line = proc.wait_for_log(r"ignoring parameters planner does not declare: (.*) \(a typo")
        assert line[1] == "reach_mm, verbose"
        assert proc.stop() == 0, proc.log()
    assert proc.log().count("does not declare") == 1


def test_a_parameter_of_the_wrong_type_stops_the_node_with_its_name(
    ros_env: dict[str, str], tmp_path: Path
) -> None:
    with processes(ros_env, tmp_path) as start:
        proc = start("graph_builder", node_command("graph_builder", "averaging:=3"))
        assert proc.wait(timeout=60) == 2, proc.log()
    assert "parameter averaging must be a str, got 3" in proc.log() and "Traceback" not in proc.log()


def test_a_colour_weight_out_of_range_stops_the_encoder_with_its_name(
    ros_env: dict[str, str], tmp_path: Path
) -> None:
    with processes(ros_env, tmp_path) as start:
        proc = start("encoder", node_command("encoder", "colour_weight:=1.5"))
        nodes = start("encoder_nodes", node_command("encoder", "node_colour_weight:=1.0"))
        assert proc.wait(timeout=120) == 2, proc.log()
        assert nodes.wait(timeout=120) == 2, nodes.log()
    assert "colour weight must be in [0, 1), got 1.5" in proc.log() and "Traceback" not in proc.log()
    assert "colour weight must be in [0, 1), got 1.0" in nodes.log() and "Traceback" not in nodes.log()
