"""The CSR node graph on a native ROS 2 install (installed to share/csr_ros/launch):

    ros2 launch csr_ros csr.launch.py [bags:="[BAG, ...]"] [rate:=1.0] [pace:=N] [params:=FILE] \\
        [annotator:=true] [map_markers:=true]

The same nodes and parameter file as `csr_launch` (csr_ros/tools/launch.py), which stands in for this file
in the venv, where `launch` is not installed: every node of csr_ros.processes.PIPELINE, plus each optional
one (OPTIONAL: the annotator, map_markers) set to true, runs with the parameter file (default: the installed
config/csr.yaml). With bags (a YAML list), the bag_player replays them once the pipeline's image and
agent-step subscriptions are matched, at `rate`; pace:=N makes it wait for csr/graph_updates as
`csr_launch --pace N` does (at most N frames without their graph update, and the nodes of PACED_PARAMS
wait longer for a frame's parts). For example:

    cd install/csr_ros/share/csr_ros && ros2 launch csr_ros csr.launch.py pace:=2 \\
        bags:="[bags/room200000/walkthrough, bags/room200000/unshuffle]"
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution, PythonExpression
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from csr_ros.config import DEFAULT_CONFIG_NAME
from csr_ros.processes import OPTIONAL, PACE_TOPIC, PACED_PARAMS, PIPELINE, PLAYER, player_wait_for

PACKAGE = "csr_ros"


def generate_launch_description() -> LaunchDescription:
    params = LaunchConfiguration("params")
    bags = LaunchConfiguration("bags")
    pace = LaunchConfiguration("pace")
    arguments = [
        DeclareLaunchArgument(
            "params",
            default_value=PathJoinSubstitution([FindPackageShare(PACKAGE), "config", DEFAULT_CONFIG_NAME]),
            description="ROS parameter file of every node",
        ),
        DeclareLaunchArgument(
            "bags", default_value="[]", description="bags to replay in order, a YAML list ([]: no bag_player)"
        ),
        DeclareLaunchArgument("rate", default_value="1.0", description="bag playback rate multiplier"),
        DeclareLaunchArgument(
            "pace",
            default_value="0",
            description="the bag_player waits for csr/graph_updates: at most N frames without their graph "
            "update (0: play at rate whatever the pipeline does)",
        ),
        *[DeclareLaunchArgument(n, default_value="false", description=f"start {n} too") for n in OPTIONAL],
    ]
    paced = PythonExpression([pace, " > 0"])
    nodes = [
        Node(package=PACKAGE, executable=name, name=name, parameters=[params], output="screen",
             condition=UnlessCondition(paced) if name in PACED_PARAMS else None)
        for name in PIPELINE
    ]  # fmt: skip
    # Paced, these nodes wait as long for a frame's parts as csr_launch --pace makes them wait.
    nodes += [
        Node(
            package=PACKAGE, executable=name, name=name, output="screen",
            parameters=[params, dict(PACED_PARAMS[name])], condition=IfCondition(paced),
        )
        for name in PIPELINE if name in PACED_PARAMS
    ]  # fmt: skip
    nodes += [
        Node(
            package=PACKAGE, executable=name, name=name, parameters=[params], output="screen",
            condition=IfCondition(LaunchConfiguration(name)),
        )
        for name in OPTIONAL
    ]  # fmt: skip
    wait_for = player_wait_for(PIPELINE)  # the pipeline's subscriptions to the bag's topics, as csr_launch
    player = Node(
        package=PACKAGE,
        executable=PLAYER,
        name=PLAYER,
        output="screen",
        condition=IfCondition(PythonExpression(["'", bags, "'.strip() not in ('', '[]')"])),
        parameters=[
            params,
            {
                "bags": bags,
                "rate": LaunchConfiguration("rate"),
                "wait_for": wait_for,
                # Substituted values are read as YAML: '""' is the empty string (no pacing).
                "pace_topic": PythonExpression(["'", PACE_TOPIC, "' if ", pace, " > 0 else '\"\"'"]),
                "max_in_flight": PythonExpression(["max(", pace, ", 1)"]),
            },
        ],
    )
    return LaunchDescription([*arguments, *nodes, player])
