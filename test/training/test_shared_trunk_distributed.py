"""The shared-trunk encoder's frame-grouped MoCo training on 2 real gloo ranks (spawned processes): each rank
encodes its part of the query frames and of each key half's frames (uneven parts; one rank with no hard-
negative frame at all), and the run has the same losses, weights and queues as 1 process on the same global
batch (up to float summation order); the ranks stay equal, rank 0 alone logs, and a 2-rank run stopped and
resumed from its state equals an uninterrupted one exactly. Also `train_encoder` under torchrun on a
frame-grouped config of the tiny training set."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
import yaml

from csr_ros.model.checkpoint import load_checkpoint
from csr_ros.training.distributed import Ranks, gather_varying_rows, split_rows
from csr_ros.training.moco import FrameBatch, MocoTrainer, TrainConfig
from test.training.test_shared_trunk_training import config, toy_frames
from test.training.test_train_distributed import REPO, STOP, TORCHRUN, WORLD, _torchrun, train_on_rank

STEPS = 6  # STOP (3) and WORLD (2) as in test_train_distributed
HARD = 4  # the first pairs (all of query frame 0, rank 0's) get a hard negative, all in one negative frame
# Measured (toy shared trunk at 64 px, 6 frames of 9 pairs, 6 steps at lr 3e-4): 1 vs 2 ranks differ by
# <= 8.2e-6 relative in the losses (already at step 1: the convolutions of 2 frames and of 1 frame sum in
# another order than those of 3), <= 1.6e-5 absolute in the weights and 3.3e-5 in the queues; the bounds
# leave about 10x room. At lr 1e-3 the curves part by 3.6 % within 6 steps, as a 1e-7 perturbation of one
# process's own initial weights makes them do (4.5 %): the toy's chaos, not the ranks.
RTOL, ATOL = 1e-4, 3e-4


def sampler(rng: np.random.Generator, batch: int) -> FrameBatch:
    """toy_frames (6 frames, 9 pairs each) with a hard negative (the key frame rolled the other way) for the
    first HARD pairs."""
    b = toy_frames(rng, 6)
    b.negative_images = np.roll(b.query_images[:1], -3, axis=2)
    b.negative_frame = np.zeros(HARD, np.int64)
    b.negative_boxes_i, b.negative_boxes_j = b.key_boxes_i[:HARD], b.key_boxes_j[:HARD]
    return b


def run_config() -> TrainConfig:
    return config(steps=STEPS, warmup_steps=2, lr=3e-4, queue_size=64, checkpoint_every=STOP, log_every=2)


def _result(trainer: MocoTrainer, lines: list[str]) -> dict:
    return {"losses": torch.tensor(trainer.losses, dtype=torch.float64), "queues": trainer.queues.clone(),
            "query": {k: v.detach().clone() for k, v in trainer.query.state_dict().items()},
            "key": {k: v.detach().clone() for k, v in trainer.key.state_dict().items()},
            "log_lines": torch.tensor(len(lines))}  # fmt: skip


def _rank_main(rank: int, init_file: str, out_dir: str) -> None:
    train_on_rank(rank, init_file, out_dir, run_config, sampler, _result)


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory: pytest.TempPathFactory) -> list[dict]:
    root = tmp_path_factory.mktemp("ranks")
    mp.start_processes(_rank_main, (str(root / "init"), str(root)), nprocs=WORLD, start_method="spawn")
    return [torch.load(root / f"rank{r}.pt", weights_only=True) for r in range(WORLD)]


def test_two_ranks_train_the_shared_trunk_as_one_process(two_ranks: list[dict]) -> None:
    one = MocoTrainer(run_config(), sampler, log=lambda s: None)
    assert one.shared
    one.train()
    got = two_ranks[0]["straight"]
    assert len(got["losses"]) == STEPS
    torch.testing.assert_close(
        got["losses"], torch.tensor(one.losses, dtype=torch.float64), rtol=RTOL, atol=0
    )
    for name, value in one.query.state_dict().items():
        torch.testing.assert_close(got["query"][name], value, rtol=RTOL, atol=ATOL)
    for name, value in one.key.state_dict().items():
        torch.testing.assert_close(got["key"][name], value, rtol=RTOL, atol=ATOL)
    torch.testing.assert_close(got["queues"], one.queues, rtol=RTOL, atol=ATOL)


def test_ranks_stay_equal_and_rank_zero_alone_logs(two_ranks: list[dict]) -> None:
    r0, r1 = (r["straight"] for r in two_ranks)
    assert torch.equal(r0["losses"], r1["losses"]) and torch.equal(r0["queues"], r1["queues"])
    assert all(torch.equal(r0["query"][k], r1["query"][k]) for k in r0["query"])
    assert int(two_ranks[0]["resumed"]["log_lines"]) > 0 and int(two_ranks[1]["resumed"]["log_lines"]) == 0


def test_a_resumed_two_rank_shared_trunk_run_equals_an_uninterrupted_one(two_ranks: list[dict]) -> None:
    for r in two_ranks:
        assert int(r["resumed_at"]) == STOP
        straight, resumed = r["straight"], r["resumed"]
        assert torch.equal(resumed["losses"], straight["losses"])
        assert torch.equal(resumed["queues"], straight["queues"])
        assert all(torch.equal(resumed["query"][k], v) for k, v in straight["query"].items())


@pytest.mark.skipif(not TORCHRUN.is_file(), reason="torchrun is not installed next to this python")
def test_torchrun_trains_a_frame_grouped_config(tmp_path: Path, files: tuple[Path, Path]) -> None:
    cfg = tmp_path / "shared.yaml"
    options = dict(encoder="shared_tiny", steps=2, batch_size=8, queue_size=32, warmup_steps=1, bf16=False,
                   device="cpu", log_every=1, checkpoint_every=1, frame_pairs_per_batch=4, pairs_per_frame=6,
                   in_batch_negatives=True)  # fmt: skip
    cfg.write_text(yaml.safe_dump(options))
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    done = _torchrun(
        ["--config", str(cfg), "--data", str(files[0]), "--threads", "1", "--out", str(out)], env
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("[train scene] step 2/2") == 1 and done.stdout.count("wrote") == 1
    assert "2 ranks (gloo)" in done.stdout
    _, encoder_config, extra = load_checkpoint(out / "encoder.pt")
    assert encoder_config.name == "shared_tiny" and extra["world_size"] == 2 and extra["steps"] == 2
    assert sorted(p.name for p in out.iterdir()) == ["encoder.pt", "state.pt"]


def test_uneven_parts_cover_every_row_once_in_rank_order() -> None:
    for n in range(7):
        parts = [split_rows(n, Ranks(r, 3)) for r in range(3)]
        assert [i for p in parts for i in range(n)[p]] == list(range(n))
        assert max(p.stop - p.start for p in parts) - min(p.stop - p.start for p in parts) <= 1
    assert split_rows(5, Ranks()) == slice(0, 5)
    x = torch.randn(3, 2)
    assert gather_varying_rows(x, Ranks()).equal(x)
