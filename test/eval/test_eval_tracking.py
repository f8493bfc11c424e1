"""The tracking measure of the evaluation suite: CSR at the configured threshold against the Opt oracle."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from csr_ros.core.phase_map import MapConfig, Phase
from csr_ros.core.types import AgentPose
from csr_ros.eval.rearrangement import EpisodeRunner, Frame
from csr_ros.model.inference import FrameFeatures
from csr_ros.sim.types import Observation


def _frame(nodes: list[list[float]], instances: list[int]) -> Frame:
    n = len(nodes)
    node = np.asarray(nodes, np.float32)
    node /= np.linalg.norm(node, axis=1, keepdims=True)
    edge = np.tile(np.float32([[0.0, 0.0, 1.0]]), (n * (n - 1), 1))
    boxes = np.float32([[10 + 40 * k, 10, 40 + 40 * k, 40] for k in range(n)])
    return Frame(boxes, np.asarray(instances, np.int64), FrameFeatures(node, edge, node.copy(), boxes))


def _observation(step: int) -> Observation:
    empty = np.zeros(0, np.int64)
    return Observation(
        np.zeros((8, 8, 3), np.uint8), np.zeros((0, 4), np.float32), empty, empty.astype(bool),
        AgentPose(0.0, 0.0, 90.0 * step, 0.0), step, "" if step == 0 else "RotateRight", True,
    )  # fmt: skip


def test_opt_is_never_below_csr_when_the_configured_threshold_is_off_the_grid() -> None:
    # Two objects seen twice: the second views are at cosine 0.7 to the first, 0 to the other object. At the
    # configured 0.65 both merge (ARI 1); at the grid's only threshold, 0.9, nothing merges.
    frames = [
        _frame([[1, 0, 0], [0, 1, 0]], [3, 4]),
        _frame([[0.7, 0, 0.714], [0, 0.7, -0.714]], [3, 4]),
    ]
    observations = [_observation(0), _observation(1)]
    runner = SimpleNamespace(mapping=MapConfig(match_threshold=0.65))
    result = EpisodeRunner.tracking(runner, Phase.WALKTHROUGH, observations, frames, (0.9,))
    assert result["csr"] == 1.0
    assert result["opt"] == 1.0 and result["opt_threshold"] == 0.65
    runner.mapping = MapConfig(match_threshold=0.9)
    frozen = EpisodeRunner.tracking(runner, Phase.WALKTHROUGH, observations, frames, (0.5,))
    assert frozen["csr"] < 1.0 and frozen["opt"] == 1.0 and frozen["opt_threshold"] == 0.5


def test_a_node_is_labelled_by_its_labelled_boxes_and_unlabelled_boxes_vote_for_nothing() -> None:
    from csr_ros.pipeline import node_instances

    # frame by frame: the boxes' instance ids (-1: covers no true box at IoU 0.5) and their global nodes
    ids = [np.array([-1, 8, -1, 5]), np.array([-1, 8, -1, 3]), np.array([8, -1, 5, 3])]
    nodes = [np.array([0, 0, 1, 2]), np.array([0, 0, 1, 2]), np.array([0, 0, 2, 2])]
    labels = node_instances(ids, nodes)
    assert labels[0] == 8  # 3 boxes of the cup, 3 loose ones: the cup's node, not "no object"
    assert labels[1] == -1  # only unlabelled boxes
    assert labels[2] == 3  # a tie of 3 and 5 (two each): the lower id, not the first seen
