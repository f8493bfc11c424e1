"""The in-process pipeline's 3D grounding on the shipped episode's depth: lifted boxes land on the objects'
ground-truth 3D boxes, every frame leaves a view, and a bag without depth takes the appearance-only path."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from csr_ros.bag.episode_bag import write_episode_bags
from csr_ros.bag.reader import read_episode
from csr_ros.core.local_graph import LocalGraph
from csr_ros.core.phase_map import MapConfig, PhaseMap
from csr_ros.core.scene_graph import SceneGraph
from csr_ros.pipeline import DetectionConfig, FrameDetector, phase_intrinsics
from test.ros_helpers import REPO_ROOT

EPISODE = REPO_ROOT / "bags" / "room200000"


@pytest.fixture(scope="module")
def walkthrough():  # noqa: ANN201
    return read_episode(EPISODE / "walkthrough")


def _centres(phase) -> dict[int, np.ndarray]:  # noqa: ANN001
    objects = phase.metadata["episode"]["objects"]
    return {int(k): np.mean(v["walkthrough"]["pose"]["box_corners"], axis=0) for k, v in objects.items()}


def test_lifted_ground_truth_boxes_land_on_the_objects(walkthrough) -> None:  # noqa: ANN001
    assert walkthrough.has_depth and walkthrough.has_camera_pose
    detector = FrameDetector(DetectionConfig(backend="gt"))
    intrinsics = phase_intrinsics(walkthrough)
    centres = _centres(walkthrough)
    pickupable = {int(k) for k, v in walkthrough.metadata["episode"]["objects"].items() if v["pickupable"]}
    errors = {True: [], False: []}
    for step in walkthrough.steps[::5]:
        boxes, ids = detector(step)
        lifted, view = detector.ground(boxes, step.depth, step.camera_pose, intrinsics)
        assert view is not None and view.depth.shape == (32, 32)
        for inst, position, ok in zip(ids.tolist(), lifted.positions, lifted.valid, strict=True):
            if ok:
                errors[inst in pickupable].append(float(np.linalg.norm(position - centres[inst])))
    # Small objects: a few cm (the depth noise and the visible surface); furniture: its near surface.
    assert len(errors[True]) > 20 and np.median(errors[True]) < 0.1, np.median(errors[True])
    assert len(errors[False]) > 20 and np.median(errors[False]) < 0.8, np.median(errors[False])


def test_a_bag_without_depth_builds_an_appearance_only_graph(walkthrough, tmp_path: Path) -> None:  # noqa: ANN001
    steps = walkthrough.steps[:4]
    obs = [dataclasses.replace(s.to_observation(), depth=None, camera_pose=None) for s in steps]
    walk, _ = write_episode_bags(tmp_path, "nodepth", obs, obs, {}, depth_format="none", camera_pose=False)
    phase = read_episode(walk)
    assert not phase.has_depth and all(s.depth is None and s.camera_pose is None for s in phase.steps)
    detector = FrameDetector(DetectionConfig(backend="gt"))
    rng = np.random.default_rng(0)
    pm = PhaseMap.create(phase.phase, MapConfig())
    for step in phase.steps:
        boxes, ids = detector(step)
        lifted, view = detector.ground(boxes, step.depth, step.camera_pose, phase_intrinsics(phase))
        assert lifted is None and view is None
        n = len(boxes)
        local = LocalGraph(boxes, rng.normal(size=(n, 8)), rng.normal(size=(n * (n - 1), 8)),
                           rng.normal(size=(n, 4)), step.step_index, ids)  # fmt: skip
        pm.add_frame(local, step.pose, step.action or None, step.action_success, step.step_index)
    graph: SceneGraph = pm.scene_graph
    assert graph.num_nodes > 0 and not graph.position_valid.any() and graph.views == []
