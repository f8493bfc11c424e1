"""Linear-probe sets: labels from the simulator's contacts, balanced classes, an 80/20 split, the CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from csr_ros.core.types import AgentPose
from csr_ros.datasets.probes import PROBE_TASKS, ProbeSet, build_probe_sets
from csr_ros.datasets.probes import main as probe_main
from csr_ros.sim.boxes import boxes_from_mask
from csr_ros.sim.rooms import configure_room, generate_room
from csr_ros.sim.world import RoomWorld


def _pose(row: np.ndarray) -> AgentPose:
    return AgentPose(*(float(v) for v in row))


@pytest.fixture(scope="module")
def probes(tmp_path_factory: pytest.TempPathFactory) -> ProbeSet:
    path = tmp_path_factory.mktemp("probe") / "probe.npz"
    build_probe_sets([200_000, 200_001], path, configurations=2, poses=10, progress=None)
    return ProbeSet.load(path)


def test_probe_labels_follow_the_simulator_contacts(probes: ProbeSet) -> None:
    ps = probes
    rng = np.random.default_rng(0)
    picks = {
        task: rng.choice(np.nonzero(ps.task == t)[0], 12, replace=False) for t, task in enumerate(PROBE_TASKS)
    }
    worlds: dict[tuple[int, int], RoomWorld] = {}
    try:
        for task, idx in picks.items():
            for s in idx:
                f = ps.frame[s]
                key = (int(ps.frame_room[f]), int(ps.frame_configuration[f]))
                if key not in worlds:
                    worlds[key] = RoomWorld(configure_room(generate_room(key[0]), key[1]))
                w = worlds[key]
                i, j, label = int(ps.instance_i[s]), int(ps.instance_j[s]), int(ps.label[s])
                sup = {k: w.supporting_receptacle(k) if w.is_pickupable(k) else None for k in (i, j)}
                if task == "support":
                    expected = 0 if sup[j] == i else 1 if sup[i] == j else 2
                else:
                    assert sup[i] is not None and sup[j] is not None
                    expected = 0 if sup[i] == sup[j] else 1
                assert label == expected, (task, i, j, sup)
                got, ids = boxes_from_mask(w.render(_pose(ps.frame_pose[f]))[1], 0.004)
                np.testing.assert_array_equal(got[ids == i][0], ps.box_i[s])
                np.testing.assert_array_equal(got[ids == j][0], ps.box_j[s])
    finally:
        for w in worlds.values():
            w.close()


def test_probe_sets_are_balanced_with_an_80_20_split(probes: ProbeSet) -> None:
    ps = probes
    for task, classes in PROBE_TASKS.items():
        train, test = ps.samples(task, "train"), ps.samples(task, "test")
        n_train, n_test = np.bincount(train.labels, minlength=len(classes)), np.bincount(test.labels)
        assert (
            len(set(n_train.tolist())) == 1 and len(set(n_test.tolist())) == 1 and len(n_test) == len(classes)
        )
        per_class = n_train[0] + n_test[0]
        assert n_train[0] == round(0.8 * per_class) and per_class >= 5
        assert ps.num_classes(task) == len(classes)
    assert (ps.frame_room >= 200_000).all()


def test_probe_refuses_train_rooms_and_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError, match="test/val split only"):
        build_probe_sets([100_000, 12], tmp_path / "p.npz", progress=None)
    with pytest.raises(SystemExit):
        probe_main(
            ["--split", "val", "--rooms", "2", "--first-seed", "109999", "--out", str(tmp_path / "p.npz")]
        )
    assert "leave the val split" in capsys.readouterr().err
    assert not (tmp_path / "p.npz").exists()
