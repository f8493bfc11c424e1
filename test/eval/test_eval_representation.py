"""The representation evaluation: retrieval and linear probes on tiny held-out sets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from csr_ros.datasets.npz import DatasetError, encode_jpeg, pack_jpegs
from csr_ros.datasets.object_matching import ObjectMatchingSet, build_object_matching_set
from csr_ros.datasets.probes import build_probe_sets
from csr_ros.datasets.retrieval import RetrievalSet, build_retrieval_triplets
from csr_ros.eval import eval_representation
from csr_ros.eval.eval_representation import (
    SHIFT_BINS_PX,
    DecodedFrames,
    fit_logistic_regression,
    object_matching_scores,
    retrieval_scores,
)
from csr_ros.model.checkpoint import save_checkpoint
from csr_ros.model.encoder import CSREncoder, get_config


@pytest.fixture(scope="module")
def heldout(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("heldout")
    build_retrieval_triplets([100_000], root / "r.npz", per_room=6, poses=12, progress=None)
    build_probe_sets([200_000, 200_001], root / "p.npz", configurations=2, poses=10, progress=None)
    build_object_matching_set([100_001, 100_002], root / "o.npz", poses=8, progress=None)
    return root / "r.npz", root / "p.npz", root / "o.npz"


def _views(room, state, instance, pickupable, moved) -> ObjectMatchingSet:
    """A hand-made object-matching set: one stored 8 x 8 frame, every view on it."""
    data, offsets = pack_jpegs([encode_jpeg(np.zeros((8, 8, 3), np.uint8), 90)])
    n = len(room)
    arrays = {
        "jpeg": data,
        "jpeg_offsets": offsets,
        "frame_room": np.zeros(1, np.int64),
        "frame_configuration": np.zeros(1, np.int32),
        "frame_pose": np.zeros((1, 4), np.float32),
        "frame_moved": np.zeros(1, bool),
        "room": np.asarray(room, np.int64),
        "configuration": np.asarray(state, np.int32),
        "instance": np.asarray(instance, np.int64),
        "pickupable": np.asarray(pickupable, bool),
        "moved": np.asarray(moved, bool),
        "frame": np.zeros(n, np.int64),
        "box": np.tile(np.asarray([0, 0, 4, 4], np.float32), (n, 1)),
    }
    return ObjectMatchingSet({}, arrays)


def test_object_matching_scores_compare_a_query_with_its_own_rooms_other_state_only() -> None:
    e = np.eye(4, dtype=np.float32)
    views = _views(
        room=[10, 10, 10, 10, 20, 20],
        state=[0, 0, 1, 1, 0, 1],
        instance=[1, 2, 1, 2, 5, 5],
        pickupable=[True, True, True, True, False, False],
        moved=[True, False, True, False, False, False],
    )
    emb = np.stack(
        [
            e[0],  # room 10, state 0, instance 1
            e[0],  # room 10, state 0, instance 2: identical to the query above, but in the query's own state
            0.8 * e[0] + 0.6 * e[1],  # room 10, state 1, instance 1: nearest to both room-10 queries
            e[2],  # room 10, state 1, instance 2
            e[3],  # room 20, state 0, instance 5
            e[0],  # room 20, state 1, instance 5: identical to room 10's queries, but another room
        ]
    )
    scores = object_matching_scores(emb, views)
    # Room 10: instance 1 right (not its state-0 twin, not room 20's copy), instance 2 wrong; room 20 right.
    assert scores["accuracy"] == pytest.approx(2 / 3) and scores["queries"] == 3
    assert scores["object_accuracy"] == 0.5 and scores["receptacle_accuracy"] == 1.0
    assert scores["moved_accuracy"] == 1.0
    assert scores["chance"] == pytest.approx((2 * 0.5 + 1 * 1.0) / 3)  # per query: 2 queries of 2, 1 of 1
    with pytest.raises(ValueError, match="embeddings for"):
        object_matching_scores(emb[:-1], views)


def test_object_matching_set_rejects_bad_flags() -> None:
    with pytest.raises(DatasetError, match="states 0 or 1"):
        _views(room=[1, 1], state=[0, 2], instance=[1, 1], pickupable=[1, 1], moved=[0, 0])


def test_object_matching_scores_on_built_views(heldout) -> None:
    views = ObjectMatchingSet.load(heldout[2])
    rng = np.random.default_rng(0)
    # One random unit vector per (room, instance): every view finds its own instance.
    keys = views.room * 10_000 + views.instance
    table = {k: v for k, v in zip(np.unique(keys), rng.normal(size=(np.unique(keys).size, 16)), strict=True)}
    perfect = np.stack([table[k] for k in keys])
    perfect /= np.linalg.norm(perfect, axis=1, keepdims=True)
    scores = object_matching_scores(perfect, views)
    assert scores["accuracy"] == 1.0 and scores["queries"] == int((views.configuration == 0).sum())
    # The same vector for every view: argmax takes the room's first state-1 view, right only by chance.
    same = object_matching_scores(np.ones((len(views), 16), np.float32) / 4, views)
    assert same["accuracy"] < 0.5 and 0.0 < same["chance"] < 0.2


def test_retrieval_scores_break_down_by_box_shift_and_move_distance(heldout) -> None:
    data = RetrievalSet.load(heldout[0])
    shift = data.moved_box_shift
    # The shift is the moved object's box, positive vs negative view: recompute one triplet by hand.
    t = 0
    k = 0 if data.moved_instance[t] == data.instance_i[t] else 1
    pos, neg = data.positive_boxes[t, k], data.negative_boxes[t, k]
    dx, dy = (pos[0] + pos[2] - neg[0] - neg[2]) / 2, (pos[1] + pos[3] - neg[1] - neg[3]) / 2
    assert shift[t] == pytest.approx(np.hypot(dx, dy), rel=1e-5)
    # Outcomes that depend on the shift alone: right from 20 px on, wrong below.
    correct = shift >= SHIFT_BINS_PX[1]
    scores = retrieval_scores(correct, data)
    assert scores["accuracy"] == pytest.approx(correct.mean())
    bins = scores["by_box_shift"]
    assert [b["min_px"] for b in bins] == list(SHIFT_BINS_PX[:-1])
    assert [b["max_px"] for b in bins] == [*SHIFT_BINS_PX[1:-1], None]  # JSON-safe: no infinity
    assert sum(b["triplets"] for b in bins) == len(data)
    for b in bins:
        if b["triplets"]:
            assert b["accuracy"] == (0.0 if b["min_px"] < SHIFT_BINS_PX[1] else 1.0)
    far = data.moved_distance >= 0.3
    assert scores["episode_move_triplets"] == int(far.sum())
    if far.any():
        assert scores["episode_move_accuracy"] == pytest.approx(correct[far].mean())
    nodes = data.is_node
    assert scores["node_accuracy"] == pytest.approx(correct[nodes].mean())


def test_decoded_frames_decode_each_frame_once_and_slice_like_the_array() -> None:
    stored = np.arange(6, dtype=np.uint8)[:, None, None, None] * np.ones((1, 2, 2, 3), np.uint8)
    calls: list[np.ndarray] = []

    def decode(frames: np.ndarray) -> np.ndarray:
        calls.append(frames)
        return stored[frames]

    a, b = np.array([4, 1, 4, 4]), np.array([1, 5])
    got_a, got_b = DecodedFrames.of(decode, a, b)
    assert len(calls) == 1 and calls[0].tolist() == [1, 4, 5]
    assert len(got_a) == 4 and len(got_b) == 2
    np.testing.assert_array_equal(got_a[0:4], stored[a])
    np.testing.assert_array_equal(got_a[1:3], stored[a[1:3]])
    np.testing.assert_array_equal(got_b[0:64], stored[b])
    (empty,) = DecodedFrames.of(decode, np.zeros(0, np.int64))
    assert len(empty) == 0 and len(calls) == 1  # nothing to decode


def test_logistic_regression_separates_separable_classes() -> None:
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(-2, 1, size=(50, 4)), rng.normal(2, 1, size=(50, 4))])
    y = np.repeat([0, 1], 50)
    w, b, mean, std = fit_logistic_regression(x, y, 2)
    predicted = (torch.from_numpy((x - mean) / std).float() @ w + b).argmax(1).numpy()
    assert (predicted == y).mean() > 0.95


def test_cli_reports_checkpoint_and_random_baseline(heldout, tmp_path: Path, capsys) -> None:
    torch.manual_seed(1)
    config = get_config("tiny")
    checkpoint = save_checkpoint(tmp_path / "enc.pt", CSREncoder(config), config, {"note": "untrained"})
    out = tmp_path / "res.json"
    args = [
        "--checkpoint",
        str(checkpoint),
        "--retrieval",
        str(heldout[0]),
        "--probes",
        str(heldout[1]),
        "--json",
        str(out),
    ]
    assert eval_representation.main(args) == 0
    printed = capsys.readouterr().out
    assert "random init (tiny)" in printed and "paper (AI2-THOR)" in printed
    assert "retrieval % by the moved box's shift" in printed and ">= 80 px" in printed
    results = json.loads(out.read_text())
    assert len(results) == 2
    for r in results.values():
        assert 0.0 <= r["retrieval"]["accuracy"] <= 1.0 and r["retrieval"]["triplets"] > 0
        assert sum(b["triplets"] for b in r["retrieval"]["by_box_shift"]) == r["retrieval"]["triplets"]
        assert 0.0 <= r["probes"]["mean"] <= 1.0
    # An object encoder is scored on the object-matching views only; the scene encoder there too.
    args += ["--object-checkpoint", str(checkpoint), "--objects", str(heldout[2])]
    assert eval_representation.main(args) == 0
    assert "object queries (chance" in capsys.readouterr().out
    results = json.loads(out.read_text())
    assert len(results) == 3
    objects_only = next(r for name, r in results.items() if name.startswith("CSR object ("))
    assert set(objects_only) == {"object_matching"}
    for r in results.values():
        assert 0.0 <= r["object_matching"]["accuracy"] <= 1.0


def test_cli_errors(tmp_path: Path, capsys) -> None:
    assert (
        eval_representation.main(
            ["--checkpoint", str(tmp_path / "none.pt"), "--probes", str(tmp_path / "none.npz")]
        )
        == 1
    )
    assert "error" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        eval_representation.main(["--checkpoint", "x.pt"])
    with pytest.raises(SystemExit):  # an object encoder needs the object-matching views
        eval_representation.main(["--object-checkpoint", "x.pt", "--probes", "p.npz"])
    assert "--object-checkpoint is scored on --objects" in capsys.readouterr().err


def test_a_shared_trunk_checkpoint_is_scored_beside_a_random_init_of_its_architecture(
    heldout, tmp_path
) -> None:
    # Before, the random-init row was always a per-pair CSREncoder, which refuses this architecture.
    from csr_ros.model.shared_trunk import random_checkpoint

    checkpoint = random_checkpoint(tmp_path / "shared.pt", "shared_tiny_colour")
    results, _ = eval_representation.evaluate_checkpoints(checkpoint, None, heldout[0], None, None)
    assert len(results) == 2 and "random init (shared_tiny_colour)" in results
    for r in results.values():
        assert 0.0 <= r["retrieval"]["accuracy"] <= 1.0 and r["retrieval"]["triplets"] > 0
