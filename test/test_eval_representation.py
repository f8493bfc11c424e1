"""The representation evaluation: retrieval and linear probes on tiny held-out sets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from csr_ros.eval import eval_representation
from csr_ros.eval.eval_representation import fit_logistic_regression, object_matching_scores
from csr_ros.model.checkpoint import save_checkpoint
from csr_ros.model.encoder import CSREncoder, get_config
from csr_ros.model.heldout import (
    ObjectMatchingSet,
    build_object_matching_set,
    build_probe_sets,
    build_retrieval_triplets,
)


@pytest.fixture(scope="module")
def heldout(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("heldout")
    build_retrieval_triplets([100_000], root / "r.npz", per_room=6, poses=12, progress=None)
    build_probe_sets([200_000, 200_001], root / "p.npz", configurations=2, poses=10, progress=None)
    build_object_matching_set([100_001, 100_002], root / "o.npz", poses=8, progress=None)
    return root / "r.npz", root / "p.npz", root / "o.npz"


def test_object_matching_scores_count_the_nearest_view_of_the_same_room(heldout) -> None:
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
    with pytest.raises(ValueError, match="embeddings for"):
        object_matching_scores(perfect[:-1], views)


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
    results = json.loads(out.read_text())
    assert len(results) == 2
    for r in results.values():
        assert 0.0 <= r["retrieval"]["accuracy"] <= 1.0 and r["retrieval"]["triplets"] > 0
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
