import os
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "csr_ros"

# Executables: on a native ROS install `ros2 run csr_ros <name>`; in this repo's venv `.venv/bin/<name>`.
CONSOLE_SCRIPTS = [
    "bench_graph_update = csr_ros.eval.bench_graph_update:main",
    "bench_sim = csr_ros.eval.bench_sim:main",
    "record = csr_ros.sim.record:main",
    "draw_episode = csr_ros.viz.top_down:main",
    "csr_markers_png = csr_ros.viz.marker_render:main",
    "bench_encoder = csr_ros.eval.bench_encoder:main",
    "build_dataset = csr_ros.datasets.training_set:main",
    "build_retrieval_set = csr_ros.datasets.retrieval:main",
    "build_probe_set = csr_ros.datasets.probes:main",
    "build_object_set = csr_ros.datasets.object_matching:main",
    "train_encoder = csr_ros.training.train_encoder:main",
    "compare_encoders = csr_ros.training.compare_encoders:main",
    "export_encoder = csr_ros.model.checkpoint:export_main",
    "train_detector = csr_ros.training.train_detector:main",
    "eval_detector = csr_ros.eval.eval_detector:main",
    "eval_representation = csr_ros.eval.eval_representation:main",
    "bench_pipeline = csr_ros.eval.bench_pipeline:main",
    "bench_link = csr_ros.eval.bench_link:main",
    "calibrate_thresholds = csr_ros.eval.calibrate:main",
    "calibrate_geometry = csr_ros.eval.calibrate_geometry:main",
    # The ROS nodes (csr_ros.nodes) and the tools that stand in for ros2cli/launch (csr_ros.tools).
    "bag_player = csr_ros.nodes.bag_player:main",
    "detector = csr_ros.nodes.detector:main",
    "encoder = csr_ros.nodes.encoder:main",
    "graph_builder = csr_ros.nodes.graph_builder:main",
    "change_detector = csr_ros.nodes.change_detector:main",
    "planner = csr_ros.nodes.planner:main",
    "annotator = csr_ros.nodes.annotator:main",
    "map_markers = csr_ros.nodes.map_markers:main",
    "sim_robot = csr_ros.nodes.sim_robot:main",
    "csr_launch = csr_ros.tools.launch:main",
    "csr_echo = csr_ros.tools.echo:main",
    "csr_demo = csr_ros.tools.demo:main",
    "csr_import = csr_ros.tools.csr_import:main",
    "csr_eval = csr_ros.eval.suite:main",
]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml"))),
        (f"share/{PACKAGE}/launch", sorted(glob("launch/*.launch.py"))),  # ros2 launch csr_ros csr.launch.py
        # The sample episodes, so the demo and the benchmarks find them in an installed package too.
        *[
            (f"share/{PACKAGE}/{d.rstrip('/')}", sorted(f for f in glob(f"{d}*") if os.path.isfile(f)))
            for d in sorted(glob("bags/room*/*/")) + sorted(glob("bags/room*/"))
        ],
    ],
    package_data={"csr_ros.model": ["weights/*.pt", "weights/*.md"]},
    install_requires=["setuptools"],
    extras_require={"test": ["pytest", "pytest-xdist", "hypothesis"]},
    zip_safe=False,
    maintainer="csr_ros developers",
    maintainer_email="csr-ros@example.org",
    description="Continuous Scene Representations (CSR) as a ROS 2 node graph",
    license="Apache-2.0",
    entry_points={"console_scripts": CONSOLE_SCRIPTS},
)
