"""The executor's Place goal (a state that views the object's 3D place, not only one that saw its node) and
its paths over the floor graph."""

from __future__ import annotations

import math

import numpy as np
import pytest

from csr_ros.core.geometry import Lifted
from csr_ros.core.state_graph import StateGraph, floor_state_graph, fuse_state_graphs
from csr_ros.core.types import AgentPose, Phase
from csr_ros.sim.env import INTERACTION_DISTANCE, RearrangementEnv
from csr_ros.sim.episode import Episode, make_episode, pose_changed
from csr_ros.sim.execute import add_fallback_views, add_views, execute_plan, order_views
from csr_ros.sim.trajectories import PoseGraph, _key, _path_to, coverage_trajectory
from test.sim.test_sim_env import _find_view

EPISODE_SEED = 4
W_NODE, U_NODE = 7, 3


@pytest.fixture(scope="module")
def episode() -> Episode:
    return make_episode(EPISODE_SEED)


@pytest.fixture(scope="module")
def env():
    e = RearrangementEnv()
    yield e
    e.close()


def test_place_in_view_is_reach_and_image_with_a_margin(env, episode) -> None:
    env.reset(episode, Phase.WALKTHROUGH)
    pose = AgentPose(env.pose.x, env.pose.y, 0.0, 30.0)  # facing +x, looking 30 degrees down
    ahead = np.array([pose.x + 1.0, pose.y, 1.5 - math.tan(math.radians(30.0))])  # the image centre
    assert env.place_in_view(pose, ahead)
    behind = ahead - np.array([2.0, 0.0, 0.0])
    assert not env.place_in_view(pose, behind)
    far = np.array([pose.x + INTERACTION_DISTANCE * 0.9, pose.y, ahead[2]])  # within reach, not the margin
    assert not env.place_in_view(pose, far) and env.place_in_view(pose, far, margin=0.0)
    edge = ahead + np.array([0.0, 0.9, 0.0])  # about 42 degrees to the left: in the image, not in its margin
    assert not env.place_in_view(pose, edge) and env.place_in_view(pose, edge, margin=0.0)
    assert not env.place_in_view(pose, np.array([np.nan, 0.0, 0.0]))


def _walk(env: RearrangementEnv, start: AgentPose, goal: AgentPose) -> list[str]:
    parents = PoseGraph(env.navigator).bfs_from(start)
    return _path_to(parents, _key(goal))


def test_a_place_goes_to_a_state_that_views_the_place(env, episode) -> None:
    """The only state that saw the walkthrough node faces away from where the object belongs (a box of
    another object put in that node): placed from there it is dropped on the floor; with place_by_view the
    executor walks to a state of the graph that has the place in view, and the Place snaps."""
    inst = episode.shuffled[0]
    goal = episode.poses(Phase.WALKTHROUGH)[inst].box_corners.mean(axis=0)
    env.reset(episode, Phase.UNSHUFFLE)
    seen = _find_view(env, inst, 0.3, 1.3)
    assert seen is not None
    pickup_pose, box = seen.pose, seen.boxes[list(seen.instance_ids).index(inst)]
    cells = sorted(
        env.navigator.largest_component(), key=lambda c: math.hypot(c[0] - goal[0], c[1] - goal[1])
    )
    view = next(
        AgentPose(x, y, yaw, horizon)
        for x, y in cells
        for yaw in (0.0, 90.0, 180.0, 270.0)
        for horizon in (30.0, 60.0, 0.0)
        if env.place_in_view(AgentPose(x, y, yaw, horizon), goal)
    )
    # The walkthrough: from the pickup pose to the view, then a half turn; the node is seen only facing away.
    walk, unshuffle = StateGraph(), StateGraph()
    unshuffle.add_observation(pickup_pose, [U_NODE], Phase.UNSHUFFLE)
    state = walk.add_observation(pickup_pose, [], Phase.WALKTHROUGH)
    env.set_agent_pose(pickup_pose)
    for action in [*_walk(env, pickup_pose, view), "RotateLeft", "RotateLeft"]:
        obs = env.step(action)
        assert obs.action_success
        state = walk.add_observation(obs.pose, [], Phase.WALKTHROUGH, action, True, state)
    away = walk.state(state).pose
    assert not env.place_in_view(away, goal)
    walk.add_observation(away, [W_NODE], Phase.WALKTHROUGH)
    fused = fuse_state_graphs(walk, unshuffle)
    start = fused.find_state(pickup_pose)
    pickup_boxes = {(start, U_NODE): box}
    place_boxes = {(fused.find_state(away), W_NODE): np.array([0.0, 0.0, 50.0, 50.0])}
    placed = {}
    for by_view in (False, True):
        env.reset(episode, Phase.UNSHUFFLE)
        env.set_agent_pose(pickup_pose)
        result = execute_plan(
            env, fused, [(W_NODE, U_NODE)], pickup_boxes, place_boxes, place_positions={W_NODE: goal},
            place_by_view=by_view,
        )  # fmt: skip
        assert result.picked == 1 and result.placed == 1
        goal_pose = episode.poses(Phase.WALKTHROUGH)[inst]
        placed[by_view] = not pose_changed(goal_pose, env.world.object_pose(inst))
    assert placed == {False: False, True: True}


def test_the_floor_graph_steps_are_the_simulators(env, episode) -> None:
    """Every transition floor_state_graph infers over a coverage trajectory's state graph succeeds in the
    simulator and lands where it says: the floor the agent stood on is free."""
    env.reset(episode, Phase.WALKTHROUGH)
    start = env.pose
    graph = StateGraph()
    state = graph.add_observation(start, [], Phase.WALKTHROUGH)
    for action in coverage_trajectory(env.navigator, start, 60):
        obs = env.step(action)
        state = graph.add_observation(obs.pose, [], Phase.WALKTHROUGH, action, obs.action_success, state)
    floor = floor_state_graph(graph)
    inferred = [t for t in floor.transitions() if t.inferred]
    assert len(inferred) > 4 * len(graph.transitions())
    for t in inferred:
        pose, ok = env.navigator.step(floor.state(t.source).pose, t.action)
        assert ok and floor.find_state(pose) == t.target, t


def test_a_graph_too_large_for_the_floor_graph_is_walked_as_it_is(env, episode) -> None:
    """A fused graph whose floor graph would pass FLOOR_MAX_STATES (a hostile one, from the topic) does not
    stop the executor: it walks the graph as it is, and says so."""
    graph = StateGraph()
    for i in range(63):
        for j in range(50):  # 3,150 positions: 50,400 floor states
            graph.add_observation(AgentPose(i * 0.25, j * 0.25, 0.0, 0.0), [], Phase.UNSHUFFLE)
    env.reset(episode, Phase.UNSHUFFLE)
    assert execute_plan(env, graph, [], {}).floor_paths is False
    small = StateGraph()
    small.add_observation(env.pose, [], Phase.UNSHUFFLE)
    assert execute_plan(env, small, [], {}).floor_paths is True


def test_a_box_far_from_its_nodes_position_is_not_what_pickup_aims_at() -> None:
    """A neighbour's box that went into the moved object's node in one frame is 0.24 m from the node's
    position: with 3D it is not recorded, and the object's own box from a later frame is."""
    graph = StateGraph()
    pose = AgentPose(0.0, 0.0, 0.0, 30.0)
    graph.add_observation(pose, [5], Phase.UNSHUFFLE)
    node_at = {5: np.array([1.0, 0.0, 0.4])}
    neighbour, own = np.array([10.0, 10.0, 40.0, 40.0]), np.array([50.0, 50.0, 80.0, 80.0])

    def at(x: float, y: float, z: float, valid: bool = True) -> Lifted:
        return Lifted(np.array([[x, y, z]]), np.array([0.1], np.float32), np.array([valid]))

    views: dict = {}
    add_views(views, graph, pose, np.array([5]), neighbour[None], at(1.0, 0.24, 0.4), node_at)
    add_views(views, graph, pose, np.array([5]), own[None], at(1.02, 0.01, 0.41), node_at)
    np.testing.assert_array_equal(views[(0, 5)], own)
    # Without positions (or without a valid one) the first sighting wins, as before.
    first: dict = {}
    add_views(first, graph, pose, np.array([5]), neighbour[None])
    add_views(first, graph, pose, np.array([5]), own[None], at(0.0, 0.0, 0.0, valid=False), node_at)
    np.testing.assert_array_equal(first[(0, 5)], neighbour)
    # A grounding of another frame (another length) is ignored, not an IndexError.
    other: dict = {}
    far = Lifted(np.full((3, 3), 9.0), np.zeros(3, np.float32), np.ones(3, bool))
    add_views(other, graph, pose, np.array([5]), neighbour[None], far, node_at)
    np.testing.assert_array_equal(other[(0, 5)], neighbour)


def test_a_box_unlike_the_moved_object_is_not_what_pickup_aims_at() -> None:
    """A touching neighbour's box that went into the moved object's node, right at its position (so the 3D
    check keeps it), is refused when it does not look like the object's walkthrough node; the object's own
    box from a later frame is recorded, and a node without a reference keeps the first sighting."""
    graph = StateGraph()
    pose = AgentPose(0.0, 0.0, 0.0, 30.0)
    graph.add_observation(pose, [5, 6], Phase.UNSHUFFLE)
    can, cone = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    neighbour, own = np.array([10.0, 10.0, 40.0, 40.0]), np.array([50.0, 50.0, 80.0, 80.0])
    references = {5: can}
    views: dict = {}
    add_views(views, graph, pose, np.array([5]), neighbour[None], features=cone[None], references=references)
    assert (0, 5) not in views  # cosine 0 with the can
    add_views(views, graph, pose, np.array([5]), own[None], features=can[None], references=references)
    np.testing.assert_array_equal(views[(0, 5)], own)
    # the threshold decides: a box at cosine 0.6 is kept at 0.5, refused at 0.7
    like = np.array([[0.6, 0.8, 0.0]])
    for threshold, kept in ((0.5, True), (0.7, False)):
        some: dict = {}
        add_views(some, graph, pose, np.array([5]), neighbour[None], features=like, references=references,
                  min_similarity=threshold)  # fmt: skip
        assert ((0, 5) in some) is kept
    # Node 6 has no reference; features of another frame (another length) or dimension are ignored.
    plain: dict = {}
    add_views(plain, graph, pose, np.array([6]), neighbour[None], features=cone[None], references=references)
    add_views(plain, graph, pose, np.array([5]), neighbour[None], features=np.stack([can, can]),
              references=references)  # fmt: skip
    np.testing.assert_array_equal(plain[(0, 6)], neighbour)
    np.testing.assert_array_equal(plain[(0, 5)], neighbour)
    other_dim: dict = {}
    add_views(other_dim, graph, pose, np.array([5]), neighbour[None], features=np.ones((1, 4)) / 2,
              references=references)  # fmt: skip
    np.testing.assert_array_equal(other_dim[(0, 5)], neighbour)


def test_the_views_most_like_the_object_are_tried_first_then_the_larger() -> None:
    """A detector box that covers the object and a neighbour is the larger and the less alike: Pickup lifts
    whichever covers more of it, so the executor tries the cleaner view first. Within reach comes first."""
    small, large = np.array([0.0, 0.0, 10.0, 10.0]), np.array([0.0, 0.0, 30.0, 20.0])
    boxes = {(1, 5): large, (2, 5): small, (3, 5): small, (4, 5): large}
    near = {1, 2, 4}
    assert order_views([1, 2, 3, 4, 6], 5, near, boxes) == [1, 4, 2, 3, 6]  # by size: state 6 has no box
    similar = {(1, 5): 0.71, (2, 5): 0.79, (3, 5): 0.95}
    assert order_views([1, 2, 3, 4, 6], 5, near, boxes, similar) == [2, 1, 4, 3, 6]
    assert order_views([1, 2, 3, 4, 6], 5, set(), boxes, similar) == [3, 2, 1, 4, 6]
    # a state within reach whose box was refused (no Pickup target) comes after a farther one with a box
    assert order_views([6, 3], 5, {6}, boxes, similar) == [3, 6]
    # add_views records the cosine of each referenced box it keeps, and no other
    graph = StateGraph()
    pose = AgentPose(0.0, 0.0, 0.0, 30.0)
    graph.add_observation(pose, [5, 6], Phase.UNSHUFFLE)
    views: dict = {}
    cosines: dict = {}
    features, references = np.array([[0.6, 0.8, 0.0], [0.0, 0.0, 1.0]]), {5: np.array([1.0, 0.0, 0.0])}
    add_views(views, graph, pose, np.array([5, 6]), np.stack([small, large]), features=features,
              references=references, similarities=cosines)  # fmt: skip
    assert set(views) == {(0, 5), (0, 6)} and cosines == {(0, 5): pytest.approx(0.6)}


def test_a_node_whose_every_box_was_refused_gets_its_most_alike_one_as_a_fallback() -> None:
    """Views from two heights can score under the appearance check (a capsule seen crouched in the walkthrough
    and standing in the unshuffle, cosine 0.47): rather than give the object up, Pickup tries the most alike
    refused box at the object's 3D position. A node with one box that passed keeps only that; a box refused
    for its 3D distance, or one whose position was not checked, is no fallback."""
    graph = StateGraph()
    poses = [AgentPose(0.0, 0.0, 0.0, 30.0), AgentPose(0.25, 0.0, 0.0, 30.0), AgentPose(0.5, 0.0, 0.0, 30.0)]
    for pose in poses:
        graph.add_observation(pose, [5, 6, 7, 8], Phase.UNSHUFFLE)
    reference = np.array([1.0, 0.0, 0.0])
    references = {5: reference, 6: reference, 7: reference, 8: reference}

    def unit(cosine: float) -> np.ndarray:
        return np.array([cosine, math.sqrt(1.0 - cosine**2), 0.0])

    def grounded(*position: float) -> Lifted:
        return Lifted(np.array([position]), np.zeros(1, np.float32), np.ones(1, bool))

    a, b, c = (np.array([k, k, k + 20.0, k + 20.0]) for k in (0.0, 30.0, 60.0))
    here = (1.0, 0.0, 0.5)
    node_at = {n: np.array(here) for n in (5, 6, 7, 8)}
    views: dict = {}
    cosines: dict = {}
    refused: dict = {}
    frames = [  # (pose, node, box, cosine, grounding)
        (0, 5, a, 0.30, grounded(*here)), (1, 5, b, 0.47, grounded(*here)), (1, 5, c, 0.40, grounded(*here)),
        (0, 6, a, 0.45, grounded(*here)), (2, 6, b, 0.62, grounded(*here)),  # one passed
        (0, 7, c, 0.49, grounded(5.0, 5.0, 5.0)),  # refused for where it is, not only for how it looks
        (0, 8, c, 0.49, None),  # its position was not checked
    ]  # fmt: skip
    for k, node, box, cosine, grounding in frames:
        add_views(views, graph, poses[k], np.array([node]), box[None], grounding, node_at,
                  features=unit(cosine)[None], references=references, similarities=cosines,
                  refused=refused)  # fmt: skip
    assert set(views) == {(2, 6)}
    assert cosines == {(2, 6): pytest.approx(0.62)}  # only what was recorded: refused cosines wait
    assert add_fallback_views(views, refused, cosines) == [5]
    assert set(views) == {(2, 6), (1, 5)}
    np.testing.assert_array_equal(views[(1, 5)], b)
    assert cosines == {(2, 6): pytest.approx(0.62), (1, 5): pytest.approx(0.47)}
    assert order_views([0, 1, 2], 5, set(), views, cosines)[0] == 1
