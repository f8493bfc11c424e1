"""Fixtures of the training tests: one torch thread (the tests' numbers must not depend on the core count),
and a tiny simulator training set with its hard-negative triplets, built once per module."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from csr_ros.datasets.retrieval import build_retrieval_triplets
from csr_ros.datasets.training_set import build_training_set

ROOMS, CONFS, POSES = [0, 1], 2, 6


@pytest.fixture(autouse=True)
def one_thread() -> None:
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(training set, triplet set) of ROOMS, CONFS configurations, POSES poses."""
    root = tmp_path_factory.mktemp("training")
    train = root / "train.npz"
    build_training_set(ROOMS, train, configurations=CONFS, poses=POSES, progress=None)
    triplets = root / "triplets.npz"
    build_retrieval_triplets([0], triplets, per_room=8, poses=POSES, splits={"train"}, progress=None)
    return train, triplets
