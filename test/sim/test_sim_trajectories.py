"""Trajectories: the coverage explorer, the GT-T heuristic and random poses, executed in the simulator."""

from __future__ import annotations

import numpy as np
import pytest

from csr_ros.core.types import CROUCH_DROP_M, NAVIGATION_ACTIONS, STANCES, AgentPose, Phase, eye_height_m
from csr_ros.sim.agent import HORIZONS, YAWS
from csr_ros.sim.env import RearrangementEnv
from csr_ros.sim.episode import make_episode
from csr_ros.sim.trajectories import (
    CROUCH_MIN_EYE_ABOVE_SURFACE,
    EYE_HEIGHT,
    CoverageModel,
    coverage_trajectory,
    heuristic_trajectory,
    heuristic_viewpoints,
    random_poses,
    run_actions,
    surface_coverage,
    surface_points,
    visibility_oracle,
)

ROOMS = (200_000, 200_003)


@pytest.fixture(scope="module")
def env() -> RearrangementEnv:
    environment = RearrangementEnv()
    yield environment
    environment.close()


def seen_pickupable(observations) -> set[int]:
    seen: set[int] = set()
    for obs in observations:
        seen.update(obs.instance_ids[obs.pickupable].tolist())
    return seen


def random_walk(env: RearrangementEnv, steps: int, rng: np.random.Generator) -> list:
    return [env.step(NAVIGATION_ACTIONS[int(rng.integers(len(NAVIGATION_ACTIONS)))]) for _ in range(steps)]


@pytest.mark.parametrize("room", ROOMS)
def test_coverage_explorer_succeeds_is_deterministic_and_beats_a_random_walk(env, room: int) -> None:
    episode = make_episode(room)
    env.reset(episode, Phase.WALKTHROUGH)
    actions = coverage_trajectory(env.navigator, episode.start_pose, budget=150)
    assert 0 < len(actions) <= 150
    assert actions == coverage_trajectory(env.navigator, episode.start_pose, budget=150)
    observations = run_actions(env, actions)
    assert all(o.action_success for o in observations), "a planned action failed in the simulator"
    explored = seen_pickupable(observations)

    env.reset(episode, Phase.WALKTHROUGH)
    walked = seen_pickupable(random_walk(env, len(actions), np.random.default_rng(room)))
    assert len(explored) > len(walked)
    pickupable = sum(1 for o in episode.objects.values() if o["pickupable"])
    assert len(explored) >= 0.4 * pickupable


@pytest.mark.parametrize("room", ROOMS)
def test_coverage_explorer_covers_every_support_surface_within_the_budget(env, room: int) -> None:
    # By the explorer's own floor-plan model: every receptacle's surfaces are sampled, most sample points can
    # be covered from some reachable pose, and the 150 steps cover nearly all of those (the receptacle-tour
    # explorer covered 45 % and 64 % of them in these rooms).
    episode = make_episode(room)
    env.reset(episode, Phase.WALKTHROUGH)
    receptacles = env.navigator.spec.receptacles
    points = surface_points(receptacles)
    assert set(points.receptacle.tolist()) == set(range(len(receptacles)))
    actions = coverage_trajectory(env.navigator, episode.start_pose, budget=150)
    covered, coverable = surface_coverage(env.navigator, episode.start_pose, actions)
    assert coverable >= 0.85 * len(points.points)
    assert covered >= 0.99 * coverable
    # A short budget covers only part of it.
    short = coverage_trajectory(env.navigator, episode.start_pose, budget=15)
    assert surface_coverage(env.navigator, episode.start_pose, short)[0] < coverable


def test_coverage_explorer_sees_most_objects(env) -> None:
    # Ground-truth check of the explorer (which itself never looks at objects): over two rooms, nearly every
    # pickupable object is in view at some step of the 150 (48 of 53; the receptacle-tour explorer saw 47).
    seen, total = 0, 0
    for room in ROOMS:
        episode = make_episode(room)
        env.reset(episode, Phase.WALKTHROUGH)
        actions = coverage_trajectory(env.navigator, episode.start_pose, budget=150)
        observations = run_actions(env, actions)
        seen += len(seen_pickupable(observations))
        total += sum(1 for o in episode.objects.values() if o["pickupable"])
    assert seen >= total - 6, f"{seen} of {total} pickupable objects seen"


def test_coverage_explorer_ignores_objects(env) -> None:
    # It uses no object ground truth: the same room in both configurations gives the same actions.
    episode = make_episode(ROOMS[0])
    env.reset(episode, Phase.WALKTHROUGH)
    walk = coverage_trajectory(env.navigator, episode.start_pose)
    env.reset(episode, Phase.UNSHUFFLE)
    assert coverage_trajectory(env.navigator, episode.start_pose) == walk


def test_budget_truncates(env) -> None:
    episode = make_episode(ROOMS[0])
    env.reset(episode, Phase.WALKTHROUGH)
    assert len(coverage_trajectory(env.navigator, episode.start_pose, budget=7)) == 7
    assert coverage_trajectory(env.navigator, episode.start_pose, budget=0) == []
    with pytest.raises(ValueError, match="budget"):
        coverage_trajectory(env.navigator, episode.start_pose, budget=-1)


@pytest.mark.parametrize("room", ROOMS)
def test_heuristic_trajectory_sees_the_shuffled_objects_in_both_phases(env, room: int) -> None:
    episode = make_episode(room)
    for phase in (Phase.WALKTHROUGH, Phase.UNSHUFFLE):
        env.reset(episode, phase)
        actions = heuristic_trajectory(env.navigator, episode, phase, None, visibility_oracle(env, episode))
        env.reset(episode, phase)
        observations = run_actions(env, actions)
        assert all(o.action_success for o in observations)
        seen = set()
        for obs in observations:
            seen.update(obs.instance_ids.tolist())
        assert set(episode.shuffled) <= seen, (
            f"{phase.name}: shuffled {episode.shuffled}, seen {sorted(seen)}"
        )


def test_heuristic_unshuffle_visits_in_reverse_order(env) -> None:
    episode = make_episode(ROOMS[1])
    env.reset(episode, Phase.WALKTHROUGH)
    _, order = heuristic_viewpoints(env.navigator, episode)
    assert len(order) >= 2
    for phase, expected in ((Phase.WALKTHROUGH, order), (Phase.UNSHUFFLE, order[::-1])):
        env.reset(episode, phase)
        poses = [o.pose for o in run_actions(env, heuristic_trajectory(env.navigator, episode, phase, None))]
        visits = []
        for view in expected:
            hits = [
                k for k, p in enumerate(poses) if (p.x, p.y, int(p.yaw_deg)) == (view.x, view.y, view.yaw_deg)
            ]
            assert hits, f"viewpoint {view} never reached"
            visits.append(min(k for k in hits if not visits or k >= visits[-1]))
        assert visits == sorted(visits)


def test_random_poses_are_distinct_valid_and_seeded(env) -> None:
    episode = make_episode(ROOMS[0])
    env.reset(episode, Phase.WALKTHROUGH)
    poses = random_poses(env.navigator, episode.start_pose, np.random.default_rng(3), 20)
    assert len(poses) == 20 and len(set(poses)) == 20
    assert all(env.navigator.is_valid_pose(p) for p in poses)
    assert poses == random_poses(env.navigator, episode.start_pose, np.random.default_rng(3), 20)
    assert env.set_agent_pose(poses[0]).pose == poses[0]
    with pytest.raises(ValueError, match="not on a free grid cell"):
        random_poses(env.navigator, AgentPose(-5.0, -5.0, 0.0, 0.0), np.random.default_rng(0), 3)


def test_heuristic_same_order_repeats_the_walkthrough_actions(env) -> None:
    # The evaluation's GT-T rows take the same views in both phases, so unmoved objects look the same.
    episode = make_episode(ROOMS[1])
    env.reset(episode, Phase.WALKTHROUGH)
    walk = heuristic_trajectory(env.navigator, episode, Phase.WALKTHROUGH, None, reverse_unshuffle=False)
    unshuffle = heuristic_trajectory(env.navigator, episode, Phase.UNSHUFFLE, None, reverse_unshuffle=False)
    assert walk == unshuffle and len(walk) > 0
    assert heuristic_trajectory(env.navigator, episode, Phase.UNSHUFFLE, None) != walk


def test_the_explorer_crouches_to_see_under_shelf_boards(env) -> None:
    # The demo room's plate (object 13) stands at the back of a shelf's bottom level, under a board: from a
    # standing eye (1.5 m) no pose within the model's range sees it, so before Crouch it was never in view.
    episode = make_episode(ROOMS[0])
    env.reset(episode, Phase.WALKTHROUGH)
    model = CoverageModel(env.navigator, (episode.start_pose.x, episode.start_pose.y))
    stance = np.arange(len(model.covers)) // (len(YAWS) * len(HORIZONS)) % len(STANCES)
    under_board = np.isfinite(model.surface.ceiling)
    standing = model.covers[stance == STANCES.index(False)].any(axis=0)
    crouching = model.covers[stance == STANCES.index(True)].any(axis=0)
    only_crouching = under_board & crouching & ~standing
    assert only_crouching.sum() >= 10, "no point under a board is coverable only crouching"
    # A crouching eye does not count a table top level with it.
    low = model.surface.points[:, 2] - 0.05 > eye_height_m(True, EYE_HEIGHT) - CROUCH_MIN_EYE_ABOVE_SURFACE
    assert not crouching[low].any()

    actions = coverage_trajectory(env.navigator, episode.start_pose, budget=150)
    assert "Crouch" in actions
    observations = run_actions(env, actions)
    assert all(o.action_success for o in observations)
    plate = [o for o in observations if 13 in o.instance_ids.tolist()]
    crouched = [o for o in plate if o.pose.crouching]
    assert len(crouched) > len(plate) / 2, "the plate is seen mostly from crouched poses"
    # The camera is CROUCH_DROP_M lower in those frames.
    assert all(abs(o.camera_pose[2, 3] - (env.eye_height - CROUCH_DROP_M)) < 1e-9 for o in crouched)
