"""Object-matching views: the episode's walkthrough and unshuffle, or two configurations; bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from csr_ros.core.types import AgentPose, Phase
from csr_ros.datasets.npz import DatasetError
from csr_ros.datasets.object_matching import ObjectMatchingSet, build_object_matching_set
from csr_ros.datasets.object_matching import main as object_matching_main
from csr_ros.datasets.probes import ProbeSet
from csr_ros.sim.boxes import boxes_from_mask
from csr_ros.sim.episode import make_episode
from csr_ros.sim.rooms import generate_room
from csr_ros.sim.world import RoomWorld


def _pose(row: np.ndarray) -> AgentPose:
    return AgentPose(*(float(v) for v in row))


@pytest.fixture(scope="module")
def object_views(tmp_path_factory: pytest.TempPathFactory) -> ObjectMatchingSet:
    path = tmp_path_factory.mktemp("objects") / "objects.npz"
    build_object_matching_set([100_000], path, poses=10, views=2, progress=None)
    return ObjectMatchingSet.load(path)


def test_object_views_are_the_episode_walkthrough_and_unshuffle(object_views: ObjectMatchingSet) -> None:
    ov = object_views
    episode = make_episode(100_000)
    assert ov.meta["across"] == "unshuffle" and len(ov) >= 10
    state0, state1 = ov.configuration == 0, ov.configuration == 1
    # Every instance has views in both states, at most 2 in each, each view in a frame of its own state.
    for state in (state0, state1):
        assert set(ov.instance[state].tolist()) == set(ov.instance.tolist())
        assert np.bincount(ov.instance[state]).max() <= 2
    np.testing.assert_array_equal(ov.frame_configuration[ov.frame], ov.configuration)
    np.testing.assert_array_equal(ov.moved, np.isin(ov.instance, episode.moved))
    assert ov.moved.any()  # room 100000's episode moves an object that both states show
    world = RoomWorld(generate_room(100_000))

    def boxes_in(phase: Phase, v: int) -> tuple[np.ndarray, np.ndarray]:
        world.arrange_objects(episode.poses(phase))
        return boxes_from_mask(world.render(_pose(ov.frame_pose[ov.frame[v]]))[1], 0.004)

    try:
        np.testing.assert_array_equal(ov.pickupable, [world.is_pickupable(int(i)) for i in ov.instance])
        for state, phase, other in (
            (state0, Phase.WALKTHROUGH, Phase.UNSHUFFLE),
            (state1, Phase.UNSHUFFLE, Phase.WALKTHROUGH),
        ):
            # A few views of each state and every moved view: the box is the instance's in that state only.
            for v in [*np.flatnonzero(state)[:3], *np.flatnonzero(state & ov.moved)]:
                got, ids = boxes_in(phase, int(v))
                np.testing.assert_array_equal(got[ids == ov.instance[v]][0], ov.box[v])
                if ov.moved[v]:
                    got, ids = boxes_in(other, int(v))
                    there = got[ids == ov.instance[v]]
                    assert not there.size or not np.array_equal(there[0], ov.box[v])
    finally:
        world.close()


def test_object_views_across_configurations_and_bad_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "conf.npz"
    assert (
        object_matching_main(
            [
                "--split",
                "test",
                "--rooms",
                "1",
                "--across",
                "configurations",
                "--poses",
                "6",
                "--out",
                str(path),
            ]
        )
        == 0
    )
    ov = ObjectMatchingSet.load(path)
    assert ov.meta["across"] == "configurations" and (ov.frame_room == 200_000).all()
    # By construction (a new configuration re-places every object): the documented meaning of `moved` there.
    np.testing.assert_array_equal(ov.moved, ov.pickupable)
    with pytest.raises(ValueError, match="test/val split only, not seeds 7 \\(train\\), 8 \\(train\\)"):
        build_object_matching_set([7, 8], tmp_path / "o.npz", progress=None)
    with pytest.raises(ValueError, match="build_object_matching_set: room seed 150000 is in no split"):
        build_object_matching_set([150_000], tmp_path / "o.npz", progress=None)
    with pytest.raises(ValueError, match="across must be one of"):
        build_object_matching_set([100_000], tmp_path / "o.npz", across="poses", progress=None)
    with pytest.raises(DatasetError, match="does not exist"):
        ObjectMatchingSet.load(tmp_path / "o.npz")
    with pytest.raises(DatasetError):
        ProbeSet.load(path)  # another format
    with pytest.raises(SystemExit):
        object_matching_main(["--split", "val", "--rooms", "1", "--across", "x", "--out", str(tmp_path)])
    assert "invalid choice" in capsys.readouterr().err
